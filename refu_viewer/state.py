"""The viewer's state: the reconstruction on screen as one frozen :class:`Current` record, and its one owner.

Threads read the record the app shows from many places: Viser's callback pool (toggles, colour modes,
exports), each browser's render worker, the threshold worker, the cache builder. None of them changes a
record: a change (the meshes at a new threshold, a new reconstruction) makes a new record
(:meth:`Current.with_meshes`, or a new :class:`Current`) and hands it to the :class:`ViewerState`, which
swaps it in with one assignment under its lock. A reader that took a record keeps a consistent view of one
reconstruction for as long as it holds it, even while newer records land.

:meth:`ViewerState.swap` is a compare-and-swap: it replaces exactly the record the change was made from,
so an update computed from a record that was replaced meanwhile (a new reconstruction landed while the
meshes were re-extracted) is dropped, never applied to the wrong reconstruction.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from refu.body.model import BodyMesh
from refu.extraction.mesh import ExtractedMesh
from refu.pipeline import Reconstruction
from refu_viewer.frames import RayRenderer


@dataclass(frozen=True, eq=False)
class Current:
    """The reconstruction on screen and what was derived from it (read-only: changes make a new record)."""

    number: int
    """The job that made ``rec`` (its submission number, from 1)."""
    rec: Reconstruction
    """The pipeline's record (its ``surfaces`` answer meshes at other thresholds)."""
    name: str
    """The sample's name, as the panel shows it."""
    meshes: Mapping[str, ExtractedMesh]
    """Mesh name -> the mesh on screen, at the threshold last applied to it (starts as ``rec.meshes``)."""
    exact: Mapping[str, RayRenderer]
    """Field name ("initial", "fusion") -> exact renderer of the live view."""
    histogram: np.ndarray | None = None
    """(bins,) counts of the grid's occupancy near the surface (the panel's histogram), or None."""
    body_estimated: BodyMesh | None = None
    """The estimator's body before optimisation, posed (None when the body was given)."""

    def __post_init__(self) -> None:
        # Read-only views and arrays: a record may be read by several threads at once.
        object.__setattr__(self, "meshes", MappingProxyType(dict(self.meshes)))
        object.__setattr__(self, "exact", MappingProxyType(dict(self.exact)))
        if self.histogram is not None:
            histogram = np.array(self.histogram)
            histogram.flags.writeable = False
            object.__setattr__(self, "histogram", histogram)

    def with_meshes(self, changed: Mapping[str, ExtractedMesh]) -> Current:
        """A new record with the meshes of ``changed`` replacing those of the same names."""
        return dataclasses.replace(self, meshes={**self.meshes, **changed})

    def shown_reconstruction(self) -> Reconstruction:
        """``rec`` with the meshes on screen (what the warp lines and exports are drawn from)."""
        return dataclasses.replace(self.rec, meshes=dict(self.meshes))


class ViewerState:
    """The one owner of the :class:`Current` record: a read is a snapshot, a change is a swap."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._current: Current | None = None

    def get(self) -> Current | None:
        """The record on screen now (None before the first reconstruction)."""
        with self._lock:
            return self._current

    def publish(self, new: Current) -> bool:
        """Show a new reconstruction's record; False (and nothing changes) when one newer than it is shown."""
        with self._lock:
            if self._current is not None and self._current.number > new.number:
                return False
            self._current = new
            return True

    def swap(self, old: Current, new: Current) -> bool:
        """Replace ``old`` by ``new`` (a change of one reconstruction); False, and nothing changes, when the
        record on screen is no longer ``old``."""
        if new.number != old.number:
            raise ValueError(f"a swap changes one reconstruction: {old.number} -> {new.number}")
        with self._lock:
            if self._current is not old:
                return False
            self._current = new
            return True
