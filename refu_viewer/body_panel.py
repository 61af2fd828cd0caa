"""The panel's "Body fit" folder and its wiring: see the fit (the bodies and MediaPipe's landmarks over the
input, :mod:`refu_viewer.overlay`; the fit's energy terms), correct it (facing yaw, one joint's three angles,
the shape phenotypes), re-run from the body, undo, save the body as ``refu.body/1`` JSON.

The app makes one :class:`BodyPanel` (``BodyPanel(app)``) and calls :meth:`BodyPanel.landed` once a
reconstruction is on screen. Re-runs and undos are reconstruction jobs (:class:`refu_viewer.body_edit.BodyRerun`
in the job's sample, run by :func:`refu_viewer.body_edit.reconstruct_or_rerun` on the app's reconstruction
worker: a newer request cancels one in flight, progress shows as for any reconstruction). The draft's preview
(posing the edited body, drawing the overlay, sending the magenta ``/body/edited`` mesh) runs on its own
:class:`refu_viewer.worker.LatestWorker`, so a dragged slider never poses or draws in a callback.

Two browsers share the panel (Viser's GUI is the server's): both see and edit the one draft, and see the
same reconstruction; each control change is applied to the draft atomically (:class:`EditHistory`), so
edits from both land. Undo restores the step below with its kept reconstruction, without computing, for
the last ``keep`` steps; older steps re-run from their body.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from refu_viewer.body_edit import (PHENOTYPE_NAMES, BodyRerun, EditHistory, body_json, describe_change,
                                   editable_joints, facing_yaw, joint_angles, with_facing_yaw, with_joint_angle,
                                   with_phenotype)
from refu_viewer.overlay import OVERLAY_COLOURS, energy_markdown, fit_overlay
from refu_viewer.samples import Sample
from refu_viewer.worker import LatestWorker

AXES = ("x (left)", "y (back)", "z (up)")
"""The joint angles' axes: Anny's world-aligned local-ref axes, named by where they point on the body."""
EDITED_NODE = "/body/edited"


class BodyPanel:
    """The "Body fit" folder of ``app`` (a :class:`refu_viewer.app.ViewerApp`) and its callbacks."""

    def __init__(self, app: Any, *, keep: int = 3, overlay_size: int = 384) -> None:
        """``keep``: steps of the undo stack that keep their reconstruction in memory."""
        self.app, self.history, self.overlay_size = app, EditHistory(keep=keep), overlay_size
        self.base_name = ""
        self.sample: Sample | None = None  # the sample the history started from (its truth, aliases, files)
        self.landmarks = None  # MediaPipe's keypoints of the image on screen: they stay while its body is edited
        self._edited_handle = None
        gui = app.server.gui
        with gui.add_folder("Body fit", expand_by_default=False):
            # A placeholder of the overlay's own size: the panel's layout does not move when the first one lands.
            self.overlay = gui.add_image(np.full((overlay_size, overlay_size, 3), 235, np.uint8), label="blue: body used, orange: before the fit, magenta: edited, "
                                         "red rings: MediaPipe landmarks", format="jpeg")
            self.energy = gui.add_markdown(energy_markdown(None))
            self.yaw = gui.add_slider("Facing (yaw)", min=-180.0, max=180.0, step=1.0, initial_value=0.0,
                                      disabled=True, hint="Degrees about +Y; 0 faces the source camera, 180 away")
            self.joint = gui.add_dropdown("Joint", list(editable_joints(None)), initial_value="upperarm01.L",
                                          disabled=True)
            self.angles = [gui.add_slider(f"Joint angle {a}", min=-90.0 if i == 1 else -180.0,
                                          max=90.0 if i == 1 else 180.0, step=1.0, initial_value=0.0, disabled=True,
                                          hint="Degrees: x-y-z Euler angles of the joint's local-ref rotation")
                           for i, a in enumerate(AXES)]
            self.shape = {n: gui.add_slider(f"Shape {n}", min=0.0, max=1.0, step=0.01, initial_value=0.5,
                                            disabled=True) for n in PHENOTYPE_NAMES}
            self.refit = gui.add_checkbox("Re-fit after the edit", False,
                                          hint="Run body reference optimisation from the edited body")
            self.rerun = gui.add_button("Re-run from body", icon="refresh", disabled=True)
            self.undo = gui.add_button("Undo", icon="arrow-back-up", disabled=True)
            self.discard = gui.add_button("Discard edits", disabled=True)
            self.save = gui.add_button("Save body (JSON)", icon="download", disabled=True)
            self.status = gui.add_markdown("No body yet.")
        self.preview = LatestWorker(lambda _n, _stop: self.draw(), name="body-preview",
                                    on_error=lambda _n, e: app.notify_error("Body preview failed", repr(e)))
        self._wire()

    # ------------------------------------------------------------------------------------ wiring
    def _wire(self) -> None:
        self.yaw.on_update(lambda _: self._edit(lambda p: with_facing_yaw(p, float(self.yaw.value))))
        for axis, slider in enumerate(self.angles):
            slider.on_update(lambda _, axis=axis, slider=slider: self._edit(
                lambda p: with_joint_angle(p, str(self.joint.value), axis, float(slider.value))))
        for name, slider in self.shape.items():
            slider.on_update(lambda _, name=name, slider=slider: self._edit(
                lambda p: with_phenotype(p, name, float(slider.value))))
        self.joint.on_update(lambda _: self.follow_draft())
        self.rerun.on_click(lambda _: self.submit_rerun())
        self.undo.on_click(lambda _: self.submit_undo())
        self.discard.on_click(lambda _: self.discard_edits())
        self.save.on_click(lambda event: self.send_body(event.client))

    def close(self) -> None:
        """Stop the preview worker."""
        self.preview.close()

    def _edit(self, change) -> None:
        before = self.history.draft
        after = self.history.edit(change)
        if after is not None and after != before:
            self.preview.submit(0)

    # ------------------------------------------------------------------------------------ actions
    def submit_rerun(self):
        """Re-run every stage after the inputs from the draft (re-fitted from it when the box is ticked); the job,
        or None when there is nothing to re-run from."""
        cur, draft = self.app.current, self.history.draft
        if cur is None or draft is None:
            self.app.notify("Nothing to re-run", "Reconstruct a sample with a body first.")
            return None
        request = BodyRerun(inputs=cur.rec.inputs, kind="edit", label=self.history.next_label(draft))
        self.status.content = f"Re-running from **{request.label}**..."
        return self.app.submit(self._job_sample(cur, request, draft), refit_body=bool(self.refit.value))

    def submit_undo(self):
        """Back to the body below the one on screen and its reconstruction (kept: shown again as it is; dropped:
        re-run from that body); the job, or None when there is nothing to undo."""
        cur, step = self.app.current, self.history.undo()
        if cur is None or step is None:
            self.app.notify("Nothing to undo", "The body on screen is the first one.")
            return None
        self.follow_draft()
        request = BodyRerun(inputs=cur.rec.inputs, kind="undo", label=step.label, kept=step.rec)
        how = "kept, no computation" if step.rec is not None else "re-running from its body"
        self.status.content = f"Undo to **{step.label}** ({how})..."
        return self.app.submit(self._job_sample(cur, request, step.params), refit_body=False)

    def _job_sample(self, cur: Any, request: BodyRerun, body: Any) -> Sample:
        """The job's sample: the one the history started from (name, ground truth, aliases) with ``request`` as
        its image and ``body``."""
        base = self.sample or Sample(name=cur.name, image=None)
        return dataclasses.replace(base, name=self.base_name or cur.name, image=request, body=body)

    def plain_request(self, job: Any, rec: Any) -> tuple[Sample, Any]:
        """``job``'s sample and options as another checkpoint can reconstruct them (the compare view's
        ``--ckpt-b``): a body edit's is the original sample with the body ``rec`` used, not re-fitted."""
        if not isinstance(job.sample.image, BodyRerun) or self.sample is None or rec.posed.params is None:
            return job.sample, job.options
        return (dataclasses.replace(self.sample, body=rec.posed.params),
                dataclasses.replace(job.options, refit_body=False))

    def discard_edits(self) -> None:
        """The draft back to the body on screen."""
        self.history.reset_draft()
        self.follow_draft()
        self.preview.submit(0)

    def send_body(self, client: Any) -> bytes | None:
        """The draft as ``refu.body/1`` JSON, downloaded by ``client`` (None: returned only); None when there is
        no body."""
        draft = self.history.draft
        if draft is None:
            return None
        data = body_json(draft)
        if client is not None:
            slug = "".join(c if c.isalnum() or c in "-_" else "_" for c in self.base_name) or "body"
            client.send_file_download(f"{slug}_body.json", data)
        return data

    # ------------------------------------------------------------------------------------ landing
    def landed(self, job: Any, current: Any) -> None:
        """A reconstruction is on screen (``current``, made by ``job``): record it in the history (a fresh one
        starts it again, a re-run goes on top, an undo's keeps its reconstruction) and show its fit."""
        request, rec = job.sample.image, current.rec
        if not isinstance(request, BodyRerun):
            self.base_name, self.sample, self.landmarks = current.name, job.sample, None
            fitted = rec.posed.estimated is not None
            self.history.start(rec.posed.params, rec, "estimated and fitted" if fitted else "given")
        elif request.kind == "edit" and rec.posed.params is not None:
            self.history.push(rec.posed.params, rec, request.label, submitted=job.sample.body)
        else:
            self.history.restored(job.sample.body, rec)
        if rec.posed.keypoints is not None:  # a re-run without a fit detects none: the image's stay on screen
            self.landmarks = rec.posed.keypoints
        editable = self.history.draft is not None
        for control in (self.yaw, self.joint, *self.angles, *self.shape.values(), self.rerun, self.discard,
                        self.save):
            control.disabled = not editable
        self.energy.content = energy_markdown(rec.posed.fit_energy)
        self.follow_draft()
        self.preview.submit(0)

    def follow_draft(self) -> None:
        """Set the controls to the draft's values (each set is a no-op edit: the value is the draft's own)."""
        draft = self.history.draft
        self.undo.disabled = not self.history.can_undo
        if draft is None:
            return
        joints = list(editable_joints(draft))
        if list(self.joint.options) != joints:
            self.joint.options = joints
        self.yaw.value = float(facing_yaw(draft))
        for slider, angle in zip(self.angles, joint_angles(draft, str(self.joint.value))):
            slider.value = float(angle)
        for name, slider in self.shape.items():
            slider.value = float(draft.shape.get(name, 0.5))

    # ------------------------------------------------------------------------------------ drawing
    def draw(self) -> np.ndarray | None:
        """Pose the draft when it differs from the body on screen, send it as the magenta mesh (or remove that),
        redraw the overlay and the status; returns the overlay ``(S, S, 3)`` uint8 (None before a reconstruction)."""
        from refu_viewer.scene import image_hwc

        cur = self.app.current
        if cur is None:
            return None
        draft, top = self.history.draft, self.history.top
        edited = None
        if draft is not None and top is not None and draft != top.params:
            edited = self.app.reconstructor.body_model().pose(draft)
        rec = cur.rec
        picture = fit_overlay(image_hwc(rec.inputs.image), rec.inputs.camera, used=rec.posed.mesh,
                              estimated=cur.body_estimated, edited=edited, landmarks=self.landmarks,
                              size=self.overlay_size)
        if self._edited_handle is not None or edited is not None:
            with self.app.server.atomic():  # the old edited mesh goes as the new one comes
                if self._edited_handle is not None:
                    self._edited_handle.remove()
                    self._edited_handle = None
                if edited is not None:
                    self._edited_handle = self.app.server.scene.add_mesh_simple(
                        EDITED_NODE, np.asarray(edited.vertices, np.float32), np.asarray(edited.faces, np.int64),
                        color=OVERLAY_COLOURS["edited"], opacity=0.45)
        # Outside atomic(): encoding the picture must not hold back other threads' messages (live frames).
        self.overlay.image = picture
        self.status.content = self.describe()
        return picture

    def describe(self) -> str:
        """The status line: the body on screen, what the draft changes, the undo stack."""
        draft, top, steps = self.history.draft, self.history.top, self.history.steps
        if top is None or draft is None:
            return "This body was given as a posed mesh: nothing to edit."
        change = describe_change(top.params, draft)
        return (f"On screen: **{top.label}**. Draft: {change if change != 'no change' else 'as on screen'}. "
                f"Undo: {len(steps) - 1} step(s), {self.history.kept()} reconstruction(s) kept in memory.")
