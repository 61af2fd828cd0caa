"""The viewer application: one Viser server around one ``Reconstructor``, the panel's callbacks, the scene of the
current reconstruction, and one render worker per connected browser.

Threads: Viser runs plain-``def`` callbacks on its thread pool; none of them renders or reconstructs.
Each kind of background work runs on one :class:`refu_viewer.worker.LatestWorker` (the newest request
wins, requests put while one runs coalesce): reconstructions (:class:`refu_viewer.jobs.ReconstructionJobs`,
a new one cancels the running one), threshold changes (``thresholds``: only the last value dragged to is
extracted, from the kept grids), and each browser's live background (its
:class:`refu_viewer.render_loop.RenderWorker`: a low-resolution preview while the camera moves, the exact
full-resolution frame once it is still; a disconnected browser's worker is closed). A cache thread builds
the cached volumes once per reconstruction. The B side of a comparison (``compare``, its ``--ckpt-b``
reconstructions), the ground-truth metrics (``truth``), turntable exports (``turntable``) and the body fit's
preview (``body``: posing an edited body, drawing the fit overlay) each run on their own LatestWorker too; B
is a frozen ``Current`` record held by ``compare`` and swapped whole.

The threading rule: the reconstruction on screen is one frozen :class:`refu_viewer.state.Current` record
owned by ``state`` (:class:`refu_viewer.state.ViewerState`). No thread changes a record; a change makes a
new one and swaps it in under the state's lock: the reconstruction thread publishes a new reconstruction,
the threshold thread swaps in the record with the re-extracted meshes (dropped when a newer reconstruction
landed meanwhile). So a worker always renders, and an export always writes, one consistent reconstruction.
Whoever swaps a record in and then sends it to the scene holds ``_showing`` for both, so the scene never
shows an older record over a newer one. The one mutable object a record holds is ``rec.surfaces``, which
memoises grids and cached volumes itself (the threshold and cache threads; each entry is replaced whole).
Every request passes the Host / Origin / token checks of :mod:`refu_viewer.access` first.
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass
from typing import Any

import viser

from refu.pipeline import MESH_NAMES, Reconstruction, Reconstructor, ReconstructOptions
from refu_viewer import access
from refu_viewer.body_edit import reconstruct_or_rerun
from refu_viewer.body_panel import BodyPanel
from refu_viewer.camera import ViewCamera, named_view, view_rays
from refu_viewer.compare import CompareView, back_split_image, build_compare_panel, split_frame
from refu_viewer.frames import Frame, render_cached_frame, render_frame, still_renderer
from refu_viewer.memory import release_memory
from refu_viewer.jobs import Job, ReconstructionJobs, describe_error
from refu_viewer.panels import (Panels, build_panels, checkpoint_markdown, histogram_counts, occupancy_histogram,
                                show_reconstruction)
from refu_viewer.render_loop import Quality, RenderWorker
from refu_viewer.samples import Sample, uploaded_sample
from refu_viewer.scene import SceneView, Visibility, export_meshes, export_view, mesh_colours
from refu_viewer.state import Current, ViewerState
from refu_viewer.truth import DISTANCE_MODE, TruthView, build_truth_panel
from refu_viewer.turntable import TurntableExporter, TurntableRequest, build_turntable_panel
from refu_viewer.viser_patches import route_upload_acks
from refu_viewer.worker import LatestWorker


@dataclass(frozen=True)
class ViewerConfig:
    """Options of the viewer (sizes, timings)."""

    preview_height: int = 64
    """Rows of a frame rendered by the exact renderer while the camera moves (no cache, or a panned view)."""
    cached_height: int = 128
    """Rows of a frame rendered from the cached grids while the camera moves."""
    full_height: int = 256
    """Rows of the exact frame rendered once the camera is still."""
    still_after: float = 0.3
    """Seconds without a camera update after which the full frame is rendered."""
    jpeg_quality: int = 85
    """Quality of the streamed background image."""
    cache_resolution: int = 128
    """Grid resolution of the cached renderer (when ``refu.rendering.cached`` is installed)."""
    use_cache: bool = True
    """Build the cached renderer for previews (off: previews use the exact renderer)."""
    grid_resolutions: tuple[str, ...] = ("64", "128", "256")
    """Occupancy-grid sizes offered in the panel."""
    grid_resolution: str = "128"
    """The one selected at start."""
    smpl_dir: str | None = None
    """Folder of the licensed SMPL / SMPL-X model files for SMPL bodies (None: the pipeline's default)."""
    error_seconds: float = 20.0
    """How long an error notification stays up (each browser shows one at a time, the newest)."""


@dataclass(frozen=True)
class RenderRequest:
    """What one browser wants to see: its camera and the live-view settings when it asked."""

    view: ViewCamera
    live: bool
    field: str
    mode: str
    reconstruction: int


class ViewerApp:
    """``refu-view``: serve the viewer for ``reconstructor`` on ``host:port`` (the next free port if taken)."""

    def __init__(self, reconstructor: Reconstructor, *, samples: list[Sample] = (), host: str = "127.0.0.1",
                 port: int = 8080, config: ViewerConfig = ViewerConfig(), verbose: bool = False,
                 require_token: bool | None = None, allowed_hosts: tuple[str, ...] = (),
                 reconstructor_b: Reconstructor | None = None) -> None:
        """``require_token``: None asks for the access token only when ``host`` is not loopback;
        ``allowed_hosts``: more names the browser may use for this machine (see :mod:`refu_viewer.access`);
        ``reconstructor_b``: a second checkpoint's (``--ckpt-b``), which reconstructs each input again as B."""
        self.reconstructor = reconstructor
        self.config = config
        self.samples = {s.name: s for s in samples}
        self.server = viser.ViserServer(host=host, port=port, verbose=verbose)
        self.access = access.policy_for(host, self.server.get_port(), require_token=require_token,
                                        extra_hosts=allowed_hosts)
        try:
            access.install(self.server, self.access)
        except RuntimeError:
            self.server.stop()
            raise
        route_upload_acks(self.server)
        self.server.scene.set_up_direction("+y")
        self.server.gui.configure_theme(control_width="large")
        self.scene = SceneView(self.server)
        ckpt = reconstructor.checkpoint
        self.panels: Panels = build_panels(self.server.gui, sample_names=list(self.samples),
                                           checkpoint_text=checkpoint_markdown(ckpt.describe(),
                                                                               reconstructor.missing_stages),
                                           resolutions=config.grid_resolutions, resolution=config.grid_resolution)
        # Ground truth, A/B comparison and turntables (refu_viewer.truth, .compare, .turntable): own folders.
        gui = self.server.gui
        self.truth = TruthView(build_truth_panel(gui), on_error=lambda e: self.notify_error("Metrics failed",
                                                                                              describe_error(e)))
        self.compare = CompareView(build_compare_panel(gui, has_b_checkpoint=reconstructor_b is not None),
                                   on_change=self._compare_changed, reconstructor_b=reconstructor_b,
                                   attach_truth=self.truth.attach,
                                   on_error=lambda e: self.notify_error("B failed", describe_error(e)))
        self.turntable = TurntableExporter(build_turntable_panel(gui, mesh_names=MESH_NAMES),
                                           cache_resolution=config.cache_resolution)
        self._lock = threading.RLock()  # the per-browser tables below
        self.state = ViewerState()
        self._showing = threading.RLock()  # a record swapped in and sent to the scene as one step (re-entrant:
        # setting a panel value from here runs its callbacks on this thread)
        self._workers: dict[int, RenderWorker] = {}
        self._loading: dict[int, Any] = {}
        self._errors: dict[int, Any] = {}  # client id -> its error notification on screen
        self._upload_count = 0
        self._uploads: dict[str, tuple[str, bytes]] = {}  # what -> (file name, content), kept for the next image
        self._upload_dir = tempfile.mkdtemp(prefix="refu-view-uploads-")
        self.last_frames: dict[int, Frame] = {}
        self.last_threshold_seconds: float | None = None
        self.jobs = ReconstructionJobs(reconstruct_or_rerun(reconstructor), on_progress=self._on_progress,
                                       on_done=self._on_done, on_error=self._on_error,
                                       on_cancelled=self._on_cancelled)
        self.thresholds: LatestWorker[float] = LatestWorker(
            lambda tau, _stop: self._apply_threshold(tau), name="threshold",
            on_error=lambda _tau, e: self.notify_error("Threshold failed", describe_error(e)))
        self._wire()
        self.body = BodyPanel(self)  # the body fit: overlay, edits, re-run from the body, undo, save
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    # ------------------------------------------------------------------------------ public
    @property
    def port(self) -> int:
        """The port actually served (Viser moves on when the asked one is taken)."""
        return self.server.get_port()

    @property
    def token(self) -> str | None:
        """The access token browsers need (None when the viewer is loopback-only)."""
        return self.access.token

    @property
    def url(self) -> str:
        """Where a browser reaches the viewer (with the access token when one is needed; for a wildcard
        bind, this machine's name)."""
        return self.url_for(self.server.get_host())

    def url_for(self, host: str) -> str:
        """The viewer's URL through ``host`` (with the token when one is needed)."""
        return access.viewer_url(host, self.port, self.token)

    @property
    def current(self) -> Current | None:
        """The reconstruction on screen, if any (a frozen record: read it again to see later changes)."""
        return self.state.get()

    def submit(self, sample: Sample, **options: Any) -> Job:
        """Reconstruct ``sample`` in the background (cancelling the running reconstruction); ``options``: more
        ``ReconstructOptions`` fields (a body edit's ``refit_body``)."""
        tau = float(self.panels.threshold.value)
        # The Reconstructor widens the kept grids' band to hold tau, so scrubbing around it needs no new query.
        options = ReconstructOptions(resolution=int(self.panels.resolution.value), threshold=tau,
                                     smpl_dir=self.config.smpl_dir, **options)
        job = self.jobs.submit(sample, options)
        self.panels.status.content = f"Queued **{sample.name}** (job {job.number})."
        for client in self.server.get_clients().values():
            old = self._loading.pop(client.client_id, None)
            if old is not None:
                old.remove()
            self._loading[client.client_id] = client.add_notification(
                "Reconstructing", f"{sample.name}: starting", loading=True, with_close_button=False)
        return job

    def worker_count(self) -> int:
        """Render workers alive (one per connected browser)."""
        with self._lock:
            return len(self._workers)

    def notify(self, title: str, body: str, color: str | None = None, *, auto_close: float | None = 6.0) -> None:
        """A notification in every connected browser."""
        for client in self.server.get_clients().values():
            client.add_notification(title, body, color=color, auto_close_seconds=auto_close)

    def notify_error(self, title: str, body: str) -> None:
        """An error notification in every connected browser, replacing the one it showed before (errors
        do not stack up) and closing itself after ``config.error_seconds``."""
        for client in list(self.server.get_clients().values()):
            self._show_error(client, title, body)

    def _show_error(self, client: Any, title: str, body: str) -> None:
        with self._lock:
            old = self._errors.pop(client.client_id, None)
        if old is not None:
            old.remove()
        handle = client.add_notification(title, body, color="red", with_close_button=True,
                                         auto_close_seconds=self.config.error_seconds)
        with self._lock:
            self._errors[client.client_id] = handle

    @property
    def upload_dir(self) -> str:
        """The folder of our copies of uploaded SMPL fits (removed by :meth:`close`)."""
        return self._upload_dir

    def close(self) -> None:
        """Stop the jobs, the render workers and the server."""
        self.jobs.close()
        for extra in (self.truth, self.compare, self.turntable, self.body):
            extra.close()
        self.thresholds.close()
        with self._lock:
            workers, self._workers = list(self._workers.values()), {}
        for w in workers:
            w.close()
        self.server.stop()
        shutil.rmtree(self._upload_dir, ignore_errors=True)  # our copies of uploaded SMPL fits only

    # ------------------------------------------------------------------------------ wiring
    def _wire(self) -> None:
        p = self.panels
        p.reconstruct.on_click(lambda _: self._submit_selected())
        p.upload_mask.on_upload(lambda _: self._stash_upload("mask", p.upload_mask.value))
        p.upload_body.on_upload(lambda _: self._stash_upload("body", p.upload_body.value))
        p.upload_image.on_upload(lambda _: self.upload(p.upload_image.value.name, p.upload_image.value.content))
        for box in [*p.show_mesh.values(), *p.show_wire.values(), p.show_body_optimised, p.show_body_estimated,
                    p.show_source_camera, p.show_warp_lines]:
            box.on_update(lambda _: self._visibility_changed())
        p.colour_mode.on_update(lambda _: self._recolour())
        p.threshold.on_update(lambda _: self.thresholds.submit(float(p.threshold.value)))
        p.camera_buttons.on_click(lambda event: self._camera_button(event.client, p.camera_buttons.value))
        for control in (p.live, p.live_field, p.live_mode):
            control.on_update(lambda _: self.refresh_views())
        p.warp_density.on_update(lambda _: self._redraw_warp_lines())
        p.export_glb.on_click(lambda event: export_meshes(event.client, *self._coloured(self.current),
                                                          "glb"))
        p.export_ply.on_click(lambda event: export_meshes(event.client, self.current, self._visibility(),
                                                          p.colour_mode.value, "ply"))
        p.export_view.on_click(lambda event: export_view(event.client))
        self._wire_compare_truth_turntable()

    def _wire_compare_truth_turntable(self) -> None:
        c, t = self.compare.panel, self.truth.panel
        self.panels.back_split.on_update(lambda _: self._show_back_split())
        c.pin.on_click(lambda _: self.pin_b())
        c.clear.on_click(lambda _: self.compare.set_b(None))
        c.mode.on_update(lambda _: self._compare_changed())
        c.split.on_update(lambda _: self.refresh_views())
        t.scale.on_update(lambda _: (self.truth.update_scale_bar(), self._recolour()))
        self.turntable.panel.export.on_click(lambda event: self.export_turntable(event.client))

    def _submit_selected(self) -> None:
        name = self.panels.samples.value
        if name in self.samples:
            self.submit(self.samples[name])

    def _stash_upload(self, what: str, uploaded: Any) -> None:
        self._uploads[what] = (str(getattr(uploaded, "name", "") or f"{what}.json"), uploaded.content)
        kept = ", ".join(f"{k} ({len(v):,} bytes)" for k, (_, v) in self._uploads.items())
        self.panels.upload_state.content = f"Kept for the next image: {kept}."

    def upload(self, name: str, content: bytes) -> Job | None:
        """An uploaded image (with any mask/body uploaded before it): reconstruct it."""
        self._upload_count += 1
        try:
            mask_name, mask = self._uploads.pop("mask", ("mask", None))
            body_name, body = self._uploads.pop("body", ("body.json", None))
            sample = uploaded_sample(name, content, mask=mask, body=body, body_name=body_name, mask_name=mask_name,
                                     upload_dir=self._upload_dir)
        except ValueError as err:
            self.panels.upload_state.content = f"Upload {self._upload_count} (**{name}**) rejected."
            self.notify_error("Upload rejected", describe_error(err))
            return None
        # Numbered: uploading the same file again visibly starts again.
        self.panels.upload_state.content = (f"Upload {self._upload_count}: **{name}** ({len(content):,} bytes) at "
                                            f"{time.strftime('%H:%M:%S')}.")
        return self.submit(sample)

    # ------------------------------------------------------------------------------ reconstruction
    def _on_progress(self, job: Job, stage: str, fraction: float) -> None:
        self.panels.progress.value = 100.0 * fraction
        self.panels.status.content = f"**{job.sample.name}**: {stage} ({100 * fraction:.0f}%)"
        for handle in list(self._loading.values()):
            handle.body = f"{job.sample.name}: {stage}"

    def _clear_loading(self) -> None:
        for handle in list(self._loading.values()):
            handle.remove()
        self._loading.clear()

    def _on_error(self, job: Job, err: BaseException) -> None:
        self._clear_loading()
        self.panels.progress.value = 0.0
        message = describe_error(err, job.sample.aliases)
        name = job.sample.name
        reason = message[len(name) + 2:] if message.startswith(f"{name}: ") else message
        self.panels.status.content = f"**{name}** failed (job {job.number}): {reason}"
        self.notify_error("Reconstruction failed", f"{name}: {reason}")

    def _on_cancelled(self, job: Job) -> None:
        self.panels.status.content = f"**{job.sample.name}** cancelled: a newer request replaced it."

    def _on_done(self, job: Job, rec: Reconstruction) -> None:
        body_estimated = None
        if rec.posed.estimated is not None:
            body_estimated = self.reconstructor.body_model().pose(rec.posed.estimated)
        renderer = dataclasses.replace(self.reconstructor.preset.renderer, background=(1.0, 1.0, 1.0))
        exact = {"initial": still_renderer(rec.initial_field, rec.surfaces.grids.get("initial"), renderer)}
        if rec.fusion_field is not None:
            exact["fusion"] = still_renderer(rec.fusion_field, rec.surfaces.grids.get("fusion"), renderer)
        grids = rec.surfaces.grids
        grid = grids.get("fusion", grids.get("initial"))
        counts = None if grid is None else histogram_counts(grid.alpha[grid.exact].cpu().numpy())
        current = Current(number=job.number, rec=rec, name=job.sample.name, meshes=rec.meshes, exact=exact,
                          histogram=counts, body_estimated=body_estimated)
        self.truth.attach(rec.inputs, job.sample.truth)
        with self._showing:
            if not self.state.publish(current):
                return  # a newer reconstruction is on screen already
            with self.server.atomic():
                show_reconstruction(self.panels, rec, histogram=counts, has_estimated_body=body_estimated is not None,
                                    has_fusion="fusion" in exact)
            meshes, mode = self._scene_colours(rec.meshes, rec)
            self.scene.show_reconstruction(dataclasses.replace(rec, meshes=meshes), body_estimated=body_estimated,
                                           mode=mode, visibility=self._visibility(),
                                           warp_count=int(self.panels.warp_density.value))
        self.compare.reconstruct_like(*self.body.plain_request(job, rec), number=job.number)
        self._compare_changed(views=False)
        if abs(float(self.panels.threshold.value) - rec.threshold) > 1e-6:
            self.thresholds.submit(float(self.panels.threshold.value))
        self._clear_loading()
        total = sum(rec.timings.values())
        self.panels.progress.value = 100.0
        self.panels.status.content = f"**{job.sample.name}** reconstructed in {total:.1f} s."
        self.notify("Reconstructed", f"{job.sample.name} in {total:.1f} s", "green")
        self.refresh_views()
        release_memory()  # the replaced reconstruction's tensors
        if self.config.use_cache:
            threading.Thread(target=self._build_caches, args=(current,), daemon=True, name="cache").start()
        self.body.landed(job, current)  # last: the panel and live views of the reconstruction go first

    def _build_caches(self, current: Current) -> None:
        """Cache the fields for previews and the threshold's cached route (``rec.surfaces`` keeps them; the
        grids' alpha is reused: only occupied vertices are queried)."""
        order = sorted(current.exact, key=lambda n: n != self.panels.live_field.value)
        for name in order:
            shown = self.current
            if shown is None or shown.number != current.number:
                return  # a newer reconstruction replaced this one
            if current.rec.surfaces.cached(name) is not None:
                continue  # a kept reconstruction shown again (a body edit's undo)
            current.rec.surfaces.build_cache(name, resolution=self.config.cache_resolution)
        release_memory()  # the build's temporaries (a full grid of queries)

    # ------------------------------------------------------------------------------ meshes
    def _visibility(self) -> Visibility:
        p = self.panels
        return Visibility(meshes={n: bool(p.show_mesh[n].value) for n in MESH_NAMES},
                          wireframes={n: bool(p.show_wire[n].value) for n in MESH_NAMES},
                          body_optimised=bool(p.show_body_optimised.value),
                          body_estimated=bool(p.show_body_estimated.value),
                          source_camera=bool(p.show_source_camera.value), warp_lines=bool(p.show_warp_lines.value))

    def _visibility_changed(self) -> None:
        self.scene.set_visibility(self._visibility())
        self._show_b_meshes()
        cur = self.current
        if cur is not None and any(m.threshold != float(self.panels.threshold.value) for m in cur.meshes.values()):
            self.thresholds.submit(float(self.panels.threshold.value))

    def _recolour(self) -> None:
        with self._showing:  # the meshes of the record on screen, not of one the threshold thread replaces
            cur = self.current
            if cur is not None:
                self.scene.show_meshes(*self._scene_colours(cur.meshes, cur.rec), self._visibility())
        self._show_b_meshes()

    def _apply_threshold(self, threshold: float) -> None:
        """Re-extract the shown meshes at ``threshold`` from the kept grids (hidden ones when shown later)."""
        cur = self.current
        if cur is None:
            return
        t0 = time.perf_counter()
        vis = self._visibility()
        wanted = [n for n in cur.meshes if vis.meshes.get(n) or vis.wireframes.get(n)]
        if vis.warp_lines and "initial" in cur.meshes and "initial" not in wanted:
            wanted.append("initial")
        changed, how = {}, set()
        for name in wanted:
            if abs(cur.meshes[name].threshold - threshold) > 1e-9:
                changed[name], kind = self._extract(cur, name, threshold)
                how.add(kind)
        if changed:
            with self._showing:
                if not self.state.swap(cur, cur.with_meshes(changed)):
                    return  # a newer reconstruction landed meanwhile: these meshes are of the old one
                self.scene.show_meshes(*self._scene_colours(changed, cur.rec), vis)
                self._score_truth()
                if "initial" in changed and vis.warp_lines:
                    self._redraw_warp_lines()
        seconds = time.perf_counter() - t0
        self.panels.histogram.image = occupancy_histogram(cur.histogram, threshold)
        sizes = ", ".join(f"{n} {len(m.vertices):,} v" for n, m in changed.items())
        self.panels.threshold_status.content = (f"tau = {threshold:.2f}: {sizes or 'nothing to re-extract'} "
                                                f"in {1000 * seconds:.0f} ms ({', '.join(sorted(how)) or '-'})")
        self.last_threshold_seconds = seconds

    def _extract(self, cur: Current, name: str, threshold: float) -> tuple[Any, str]:
        """The mesh at ``threshold`` and how it was made: ``rec.surfaces`` decides (its cached route when the
        field's cache is built and the grid covers ``threshold``, else a field query, widening the band)."""
        route = cur.rec.surfaces.route(name, threshold)  # before mesh(): a field query may widen the grid
        return cur.rec.mesh(name, threshold), route

    def _redraw_warp_lines(self) -> None:
        with self._showing:
            cur = self.current
            if cur is None:
                return
            self.scene.show_warp_lines(cur.shown_reconstruction(), count=int(self.panels.warp_density.value),
                                       visible=bool(self.panels.show_warp_lines.value))

    # ------------------------------------------------------------------------------ live view
    def _connect(self, client: Any) -> None:
        worker = RenderWorker(lambda req, q, stop: self._render(req, q, stop),
                              lambda frame, req, q: self._deliver(client, frame, req, q),
                              still_after=self.config.still_after, name=f"render-{client.client_id}",
                              on_error=lambda e: self._show_error(client, "Render failed", describe_error(e)))
        with self._lock:
            self._workers[client.client_id] = worker
        client.camera.on_update(lambda _: self._request(client))
        self._camera_button(client, "start")

    def _disconnect(self, client: Any) -> None:
        with self._lock:
            worker = self._workers.pop(client.client_id, None)
            self._loading.pop(client.client_id, None)
            self._errors.pop(client.client_id, None)
            self.last_frames.pop(client.client_id, None)
        if worker is not None:
            worker.close()
        release_memory()

    def _camera_button(self, client: Any, name: str) -> None:
        cur = self.current
        source = cur.rec.inputs.camera if cur is not None else self.reconstructor.camera
        view = named_view(source, name)
        targets = [client] if client is not None else list(self.server.get_clients().values())
        for c in targets:
            with c.atomic():
                c.camera.fov = view.fov
                c.camera.position = view.position
                c.camera.look_at = (0.0, 0.0, 0.0)
                c.camera.up_direction = (0.0, 1.0, 0.0)

    def refresh_views(self) -> None:
        """Render every browser's current camera again (settings or reconstruction changed)."""
        for client in list(self.server.get_clients().values()):
            self._request(client)

    def _request(self, client: Any) -> None:
        cur = self.current
        number = -1 if cur is None else cur.number
        with self._lock:
            worker = self._workers.get(client.client_id)
        if worker is None:
            return
        try:
            view = ViewCamera.from_client(client.camera)
        except (AssertionError, ValueError):
            return  # the browser has not reported its camera yet
        p = self.panels
        worker.submit(RenderRequest(view=view, live=bool(p.live.value), field=str(p.live_field.value),
                                    mode=str(p.live_mode.value), reconstruction=number))

    def _render(self, request: RenderRequest, quality: Quality, should_stop) -> Frame | None:
        cur = self.current
        if cur is None or not request.live or cur.number != request.reconstruction:
            return None
        frame = self._render_one(cur, request, quality, should_stop)
        b = self.compare.split_b()
        if b is None or frame is None:
            return frame
        other = self._render_one(b, request, quality, should_stop)  # B through the same camera
        return frame if other is None else split_frame(frame, other, self.compare.split)

    def _render_one(self, cur: Current, request: RenderRequest, quality: Quality, should_stop) -> Frame | None:
        name = request.field if request.field in cur.exact else "initial"
        if quality == "preview":
            volume = cur.rec.surfaces.cached(name)
            if volume is not None:
                frame = render_cached_frame(volume, request.view, height=self.config.cached_height, mode=request.mode)
                if frame is not None:
                    return frame
            height = self.config.preview_height
        else:
            height = self.config.full_height
        return render_frame(cur.exact[name], view_rays(request.view, height), mode=request.mode,
                            should_stop=should_stop)

    def _deliver(self, client: Any, frame: Frame | None, request: RenderRequest, quality: Quality) -> None:
        if frame is None:
            client.scene.set_background_image(None)
            return
        client.scene.set_background_image(frame.rgb, format="jpeg", jpeg_quality=self.config.jpeg_quality,
                                          depth=frame.depth)
        with self._lock:
            self.last_frames[client.client_id] = frame
        H, W = frame.rgb.shape[:2]
        self.panels.frame_status.content = (f"{quality}: {W}x{H} {frame.mode} ({frame.renderer}) in "
                                             f"{1000 * frame.seconds:.0f} ms")

    # ------------------------------------------------------------------------------ truth, compare, turntable
    def _scene_colours(self, meshes: Any, rec: Reconstruction) -> tuple[Any, str]:
        """``meshes`` of ``rec`` and the scene's colour mode for them: in the distance mode, recoloured by
        their distance to the truth and shown in vertex colour."""
        mode = str(self.panels.colour_mode.value)
        if mode != DISTANCE_MODE:
            return meshes, mode
        return self.truth.recolour(meshes, rec), "colour"

    def _coloured(self, cur: Current | None) -> tuple[Current | None, Visibility, str]:
        """Export arguments: the record with its meshes as the scene colours them, visibility, mode."""
        if cur is None:
            return None, self._visibility(), "colour"
        meshes, mode = self._scene_colours(cur.meshes, cur.rec)
        return cur.with_meshes(meshes), self._visibility(), mode

    def _show_back_split(self) -> None:
        cur = self.current
        if cur is not None:
            self.panels.back_compare.image = back_split_image(cur.rec, float(self.panels.back_split.value))

    def pin_b(self) -> None:
        """Pin the reconstruction on screen as B."""
        cur = self.current
        if cur is not None:
            self.compare.set_b(cur, label=f"pinned {cur.name} (job {cur.number})")

    def _show_b_meshes(self) -> None:
        cur = self.current
        self.compare.show_b_meshes(self.server, {} if cur is None else cur.meshes, self._visibility().meshes,
                                   self._scene_colours)

    def _score_truth(self) -> int:
        """Metrics of A (and B) against their ground truth, in the background."""
        cur, b = self.current, self.compare.b
        records = {} if cur is None else {"A": cur.shown_reconstruction()}
        if b is not None:
            records["B"] = b.shown_reconstruction()
        return self.truth.score(records)

    def _compare_changed(self, *, views: bool = True) -> None:
        """B or the comparison mode changed: redraw B's meshes, rescore, re-render the split views."""
        self._show_b_meshes()
        self._score_truth()
        if views:
            self.refresh_views()

    def export_turntable(self, client: Any) -> int | None:
        """Film the reconstruction on screen as the turntable panel says and send it to ``client``."""
        cur = self.current
        if cur is None:
            return None
        options = self.turntable.options_from_panel()

        def colours(mesh):
            shown, mode = self._scene_colours({options.mesh: mesh}, cur.rec)
            return mesh_colours(shown[options.mesh], options.mesh, mode)

        return self.turntable.submit(TurntableRequest(current=cur, options=options, colours=colours,
                                                      live_mode=str(self.panels.live_mode.value), client=client))
