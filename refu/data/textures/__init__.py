"""Procedural appearance of refu-synth's clothed people: per-vertex sRGB colours from rest-pose positions.

Every vertex of a synthetic subject belongs to a layer (skin, one garment, hair, shoes) and has a rest
position (metres, our axes: +Y up, facing +Z, +X the person's left; origin at the body root; A-pose).
Colours are pure functions of that rest position, of the body's :class:`Landmarks` and of a frozen look
drawn once per subject by a ``sample_*`` function (all randomness lives there, as parameters and seeds),
so patterns stay glued to the body in any pose. Garment patterns live in body-attached cylindrical
charts, one round the torso (theta = atan2(x - axis_x, z - axis_z), 0 = front) and one round each limb,
with repeats rounded so they close up all the way round; logos, numbers, pockets and fastenings sit at
fixed places on the front or the back; seams darken the sides. Skin carries the face (lips, eyebrows,
eyes) from the landmarks. Pattern features are >= ~1.5 cm because colours live on 4-8 mm vertices.
``python -m refu.data.textures --preview OUT.png`` paints every garment kind, skin tones, hair and
shoes on a capsule mannequin, front and back side by side.

The package: :mod:`~refu.data.textures.common` (landmarks, palettes, noise and chart helpers),
:mod:`~refu.data.textures.garments` (garment looks and colours), :mod:`~refu.data.textures.appearance`
(skin, hair and shoes) and :mod:`~refu.data.textures.preview` (the preview sheet and its command).
"""

from refu.data.textures.appearance import (
    HairLook, ShoeLook, SkinTone, hair_colors, sample_hair_look, sample_shoe_look, sample_skin_tone, shoe_colors,
    skin_colors,
)
from refu.data.textures.common import (
    BEIGE, BLACK, BLUE, BROWN, BURGUNDY, CAMEL, CHARCOAL, CORAL, CREAM, DENIMS, FOREST, GARMENT_KINDS, GOLD, GREEN,
    GREY, KHAKI, LAVENDER, LIGHT_GREY, MINT, MUSTARD, NAVY, OLIVE, ORANGE, PINK, PURPLE, RED, RGB, SKY, TEAL, WHITE,
    YELLOW, BackDetail, FrontDetail, GarmentKind, Landmarks, LogoShape, Pattern, example_landmarks,
)
from refu.data.textures.garments import GarmentLook, garment_colors, sample_garment_look
from refu.data.textures.preview import main, render_preview

__all__ = [
    "BEIGE", "BLACK", "BLUE", "BROWN", "BURGUNDY", "CAMEL", "CHARCOAL", "CORAL", "CREAM", "DENIMS", "FOREST",
    "GARMENT_KINDS", "GOLD", "GREEN", "GREY", "KHAKI", "LAVENDER", "LIGHT_GREY", "MINT", "MUSTARD", "NAVY", "OLIVE",
    "ORANGE", "PINK", "PURPLE", "RED", "RGB", "SKY", "TEAL", "WHITE", "YELLOW", "BackDetail", "FrontDetail",
    "GarmentKind", "GarmentLook", "HairLook", "Landmarks", "LogoShape", "Pattern", "ShoeLook", "SkinTone",
    "example_landmarks", "garment_colors", "hair_colors", "main", "render_preview", "sample_garment_look",
    "sample_hair_look", "sample_shoe_look", "sample_skin_tone", "shoe_colors", "skin_colors",
]
