"""``python -m refu.data.textures --preview OUT.png [--seed S]``: writes the preview sheet of sampled looks
(see :mod:`refu.data.textures.preview`)."""

from refu.data.textures.preview import main

if __name__ == "__main__":
    main()
