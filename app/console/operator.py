"""The operator's controls, built in the operator's own ``client.gui`` and
``client.scene`` once they entered the token: E-stop, home, calibrate; drawing an ROI
or polyline by clicking on the cloud; plan and probe parameters with a live preview;
run, pause, resume, cancel.

Each control reads its values on the server and passes them through the controller's
checks; a refusal becomes a notification in the operator's browser. Nothing here is in
the shared scene or GUI, so observers never get these controls.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

from analysis.planning import Plan, PlanError
from app.bench.wording import counted
from app.console.control import (
    PLAN_KINDS,
    ControlError,
    Controller,
    PlanParameters,
    plan_from_drawing,
    probe_settings,
)
from app.console.drawing import MODES, Drawing, DrawingError
from app.console.page.toasts import AlarmToasts
from app.console.picking import Pick, PickError, pick, screen_ray, surface_heights
from app.console.views import LIFT_MM, MARKER_RADIUS_MM
from app.recording.jobs import failure_message
from app.recording.scan_state import ACTIVE_STATES
from hardware.interfaces import ProbeSettings

log = logging.getLogger(__name__)
MM = 0.001
VERTEX_RGB = (0, 200, 255)
"""The drawn ROI or polyline and its vertices: cyan, unlike every material's colour."""
PREVIEW_RGB = (230, 0, 230)
"""Planned targets (magenta), as the scan draws them once it runs."""
VERTEX_SIZE_MM = 2.0
OVERLAY_LIFT_MM = 2.5
"""Drawing and preview sit this far above the cloud's top under them, mm, so the cloud
never hides them: the top is taken from one frame, and a later frame can sit 2 mm higher
(the D400's disparity steps, ± 1 mm at 340 mm, SIMULATION.md) with 0.5 mm of noise on
that."""
PROBE_TOP_MM = LIFT_MM + 2 * MARKER_RADIUS_MM
"""The top of a probe's marker above its contact, mm (the map lies under it)."""
LAYER_RADIUS_MM = 10.0
"""How far around an overlay's point the probes and map of earlier scans are looked
for, mm (a spokes map spans the gaps between its probes, up to a few mm)."""
OUTLINE_STEP_MM = 1.0
"""The outline follows the surface in steps this long, mm."""


class LatestCloud:
    """The newest live cloud's points (N, 3) mm, for picking."""

    def __init__(self) -> None:
        self._points: np.ndarray | None = None
        self._lock = threading.Lock()

    def update(self, points_mm: np.ndarray) -> None:
        with self._lock:
            self._points = np.asarray(points_mm)

    def points(self) -> np.ndarray | None:
        with self._lock:
            return self._points


@dataclass
class Limit:
    """A number field's allowed range; what the server keeps when a browser sends more."""

    handle: Any
    name: str
    unit: str
    lo: float
    hi: float
    whole: bool
    used: float
    """The value in force (the last one in range), in ``unit``."""

    def words(self, value: float) -> str:
        unit = f" {self.unit}" if self.unit else ""
        return f"{value:g}{unit}"


KIND_PARAMETERS = {
    "spokes": ("n_spokes", "spoke_step", "margin"),
    "raster": ("raster_step",),
    "polyline": ("spacing", "offset"),
    "single": (),
    "active": ("boundary_class", "budget", "tolerance"),
}
"""The Plan panel's fields each plan kind uses (the others are hidden)."""


class OperatorPanel:
    """The controls of the one operator's browser."""

    def __init__(
        self,
        client: viser.ClientHandle,
        controller: Controller,
        cloud: LatestCloud,
        *,
        base_probe: ProbeSettings | None = None,
        plane_z_mm: float = 0.0,
        pinned: Any = None,
        toasts: AlarmToasts | None = None,
    ) -> None:
        """``pinned``: the container (a tab of the browser's status panel) the E-STOP and
        Home go into; without it the panel makes a floating one of its own. ``toasts``:
        where the E-stop's notification is kept (closed when the bench recovers)."""
        self.toasts = toasts or AlarmToasts()
        self.client = client
        self.controller = controller
        self.cloud = cloud
        self.plane_z_mm = plane_z_mm
        self.base_probe = base_probe or ProbeSettings()
        self.drawing = Drawing()
        self.preview: Plan | None = None
        self.preview_heights: np.ndarray | None = None
        self._lock = threading.RLock()  # a control's handler may set another control
        gui = client.gui
        self.folders: list[Any] = []

        # E-STOP and Home sit in the pinned status panel (never scrolled away); the
        # rest is in the control panel.
        own_panel = None
        if pinned is None:
            own_panel = gui.add_panel(order=-100)
            pinned = own_panel.add_tab("Bench", viser.Icon.ALERT_OCTAGON)
            own_panel.float(x=12, y=-12, width=320)
        self._own_panel = own_panel
        with pinned:
            self.estop_button = gui.add_button(
                "E-STOP",
                color="red",
                icon=viser.Icon.HAND_STOP,
                hint="stops the bench at once and latches an alarm",
                order=0,
            )
            self.home_button = gui.add_button(
                "Home", hint="clears a latched alarm and homes", order=1
            )
        self.estop_key = gui.add_command(
            "E-STOP",
            description="stops the bench at once and latches an alarm",
            hotkey="escape",
            icon=viser.Icon.HAND_STOP,
        )
        self.pinned_controls: list[Any] = [self.estop_button, self.home_button, self.estop_key]

        bench = gui.add_folder("Bench", order=-10, expand_by_default=False)
        self.folders.append(bench)
        with bench:
            self.calibrate_button = gui.add_button(
                "Calibrate camera",
                hint="needs the calibration target on the bench",
                disabled=not controller.has_camera,
            )

        draw = gui.add_folder("Draw", order=-9)
        self.folders.append(draw)
        with draw:
            self.draw_active = gui.add_checkbox(
                "Click adds a vertex",
                initial_value=True,
                hint="click on the sample; shift-drag a rectangle for a box ROI",
            )
            self.mode = gui.add_dropdown("Shape", options=list(MODES), initial_value="polygon")
            self.close_button = gui.add_button("Close polygon")
            self.undo_button = gui.add_button("Undo")
            self.clear_button = gui.add_button("Clear")
            self.drawing_status = gui.add_markdown("click on the sample to start an ROI")

        plan = gui.add_folder("Plan", order=-8)
        self.folders.append(plan)
        self.limits: dict[str, Limit] = {}
        limit = self._limited
        with plan:
            self.kind = gui.add_dropdown("Plan", options=list(PLAN_KINDS), initial_value="spokes")
            self.n_spokes = limit("Spokes", "", 8, 2, 64, whole=True)
            self.spoke_step = limit("Spoke step", "mm", 2.0, 0.1, 50.0, step=0.1)
            self.margin = limit("Margin", "mm", 3.0, 0.0, 50.0, step=0.5)
            self.raster_step = limit("Raster step", "mm", 2.0, 0.1, 50.0, step=0.1)
            self.spacing = limit("Line spacing", "mm", 2.0, 0.1, 50.0, step=0.1)
            self.offset = limit("Line offset", "mm", 0.0, 0.0, 20.0, step=0.5)
            classes = list(controller.state.classes)
            focus = controller.state.focus_class
            self.boundary_class = gui.add_dropdown(
                "Boundary of",
                options=classes or ["(no classifier)"],
                initial_value=focus if focus in classes else None,
                hint="the class whose boundary the active search follows",
            )
            self.budget = limit("Budget", "probes", 60, 3, 2000, whole=True)
            self.tolerance = limit(
                "Tolerance", "mm", 0.0, 0.0, 20.0, step=0.1, hint="0: use the whole budget"
            )
            self.preview_text = gui.add_markdown("draw an ROI to see the plan")
            self.run_button = gui.add_button("Run", color="green", disabled=True)
            self.run_note = gui.add_markdown("", visible=False)
            # after Run: optional, and Run stays in view on a laptop's 1366x625
            self.label = gui.add_text(
                "Label (for training)", initial_value="", hint="optional: the samples' class"
            )

        probe = gui.add_folder("Probe settings", order=-7, expand_by_default=False)
        self.folders.append(probe)
        contact = self.base_probe.contact_threshold_n
        with probe:
            self.depth_limit = limit(
                "Depth limit", "mm", self.base_probe.depth_limit_mm, 0.1, 40.0, step=0.1
            )
            self.force_threshold = limit(
                "Force threshold",
                "N",
                self.base_probe.force_threshold_n,
                math.floor(contact * 10 + 1) / 10,  # above the contact threshold
                math.ceil(controller.force_limit_n * 10 - 1) / 10,  # below the force limit
                step=0.1,
                hint=f"below the bench's force limit of {controller.force_limit_n:g} N",
            )
            self.feed = limit("Feed", "mm/s", self.base_probe.feed_mm_s, 0.05, 10.0, step=0.05)
            self.force_note = gui.add_markdown("", visible=False)

        job = gui.add_folder("Job", order=-6)
        self.folders.append(job)
        with job:
            self.pause_button = gui.add_button("Pause")
            self.resume_button = gui.add_button("Resume")
            self.cancel_button = gui.add_button(
                "Cancel", hint="cancels the running and queued jobs"
            )

        self._planned = False
        """The preview holds a plan that passed every check (Run waits only on the bench)."""
        self.force_warning = ""
        """Why the probe settings would trip the force limit (empty: they would not)."""
        self._run_lock = threading.Lock()
        self._wire()
        self._unsubscribe = controller.state.subscribe(self._state_changed)

    # -- limits ---------------------------------------------------------------------------

    def _limited(
        self,
        name: str,
        unit: str,
        initial: float,
        lo: float,
        hi: float,
        *,
        whole: bool = False,
        step: float = 1.0,
        hint: str | None = None,
    ) -> Any:
        """A number field whose range the server enforces. The browser is given no
        min or max (it would clamp silently); the label shows the range, and a value
        outside it is clamped here with a notification that says what was entered, what
        is allowed and what is used."""
        span = f"{lo:g} to {hi:g}" + (f" {unit}" if unit else "")
        label = f"{name} ({unit})" if unit else name
        handle = self.client.gui.add_number(
            label,
            initial,
            step=1 if whole else step,
            hint=f"{hint}; allowed: {span}" if hint else f"allowed: {span}",
        )
        key = name.lower()
        self.limits[key] = Limit(handle, name, unit, lo, hi, whole, float(initial))
        handle.on_update(lambda _e: self._guarded(lambda: self._enforce(key)))
        return handle

    def _enforce(self, key: str) -> None:
        limit = self.limits[key]
        raw = limit.handle.value
        try:
            value = float(raw)
        except (TypeError, ValueError):
            value = math.nan
        if not math.isfinite(value):
            limit.handle.value = limit.used
            raise ControlError(
                f"{limit.name}: {raw!r} is not a number; keeping {limit.words(limit.used)}"
            )
        used = min(max(value, limit.lo), limit.hi)
        if limit.whole:
            used = float(round(used))
        limit.used = used
        if used != value:
            self.client.add_notification(
                f"{limit.name} changed to {limit.words(used)}",
                f"{limit.words(value)} was entered; {limit.name.lower()} must be between "
                f"{limit.words(limit.lo)} and {limit.words(limit.hi)}, so "
                f"{limit.words(used)} is used.",
                color="yellow",
                auto_close_seconds=10.0,
            )
            limit.handle.value = int(used) if limit.whole else used

    def _show_kind_parameters(self) -> None:
        kind = str(self.kind.value)
        shown = set(KIND_PARAMETERS.get(kind, ()))
        for name in {n for names in KIND_PARAMETERS.values() for n in names}:
            getattr(self, name).visible = name in shown

    # -- wiring --------------------------------------------------------------------------

    def _wire(self) -> None:
        # E-STOP takes none of the panel's locks: nothing the panel is doing delays it
        self.estop_button.on_click(lambda _event: self._estop())
        self.estop_key.on_trigger(lambda _event: self._estop())
        self._on(self.home_button, lambda: self._notify_job("Homing", self.controller.home()))
        self._on(
            self.calibrate_button,
            lambda: self._notify_job("Calibrating", self.controller.calibrate()),
        )
        self._on(self.close_button, lambda: self._edit(self.drawing.close))
        self._on(self.undo_button, lambda: self._edit(self.drawing.undo))
        self._on(self.clear_button, lambda: self._edit(self.drawing.clear))
        self._on(self.run_button, self._run)
        self._on(self.pause_button, lambda: self._notify_job("Pausing", self.controller.pause()))
        self._on(self.resume_button, lambda: self._notify_job("Resuming", self.controller.resume()))
        self._on(
            self.cancel_button, lambda: self._notify_job("Cancelling", self.controller.cancel())
        )
        self.mode.on_update(lambda _e: self._guarded(self._mode_changed))
        self.kind.on_update(lambda _e: self._show_kind_parameters())
        self._show_kind_parameters()
        for handle in (
            self.kind,
            self.n_spokes,
            self.spoke_step,
            self.margin,
            self.raster_step,
            self.spacing,
            self.offset,
            self.boundary_class,
            self.budget,
            self.tolerance,
            self.depth_limit,
            self.force_threshold,
            self.feed,
        ):
            handle.on_update(lambda _e: self._guarded(self._update_preview))
        self.client.scene.on_click()(self._clicked)
        self.client.scene.on_rect_select(modifier="shift")(self._rect_selected)

    def _on(self, button: Any, action: Callable[[], object]) -> None:
        button.on_click(lambda _event: self._guarded(action))

    def _guarded(self, action: Callable[[], object]) -> None:
        """Run ``action``; a refusal is shown to the operator, nothing else changes."""
        try:
            with self._lock:
                action()
        except (ControlError, PlanError, DrawingError, PickError) as error:
            self.client.add_notification(
                "Refused", str(error), color="yellow", auto_close_seconds=8.0
            )
        except Exception as error:
            log.exception("operator action failed")
            self.client.add_notification(
                "Failed",
                f"an internal error ({type(error).__name__}: {error}); nothing was changed, "
                "and the console's log has the details",
                color="red",
                auto_close_seconds=12.0,
            )

    def _notify_job(self, what: str, job_id: int) -> None:
        self.client.add_notification(what, f"job {job_id}", auto_close_seconds=4.0)

    # -- actions -------------------------------------------------------------------------

    def _estop(self) -> None:
        try:
            self.controller.estop()
        except Exception as error:
            log.exception("the E-stop could not reach the bench")
            self.toasts.show(
                self.client,
                "E-stop not confirmed",
                f"The console could not reach the bench ({failure_message(error)}). Use the "
                "hardware E-stop on the bench.",
            )
            return
        self.toasts.show(
            self.client,
            "E-stop",
            "The bench stopped and latched an alarm. Check the sample and the tool, then "
            "press Home to clear the alarm and re-home before going on.",
        )

    # -- Run and the bench ---------------------------------------------------------------

    def run_blocked(self) -> str:
        """Why Run is off whatever the plan (empty: it is not): a job running or queued,
        an alarm latched, a bench that does not answer."""
        bench = self.controller.state.bench
        if bench is not None and not bench.connected:
            return (
                "the bench does not answer: check its USB cable and power, then restart the console"
            )
        if bench is not None and bench.alarm:
            return f"the bench is in alarm ({bench.alarm}): press Home to clear it"
        _, jobs = self.controller.state.snapshot()
        active = sorted((job.id, job.state) for job in jobs.values() if job.state in ACTIVE_STATES)
        if active:
            job_id, job_state = active[-1]
            return f"job {job_id} is {job_state}: wait for it to end, or press Cancel"
        return ""

    def _show_run(self) -> None:
        """Run on or off, and why, from the preview and the bench as they are now."""
        with self._run_lock:
            blocked = self.run_blocked() if self._planned else ""
            self.run_button.disabled = not self._planned or bool(blocked)
            self.run_note.content = f"Run is off: {blocked}" if blocked else ""
            self.run_note.visible = bool(blocked)

    def _state_changed(self, what: str) -> None:
        if what != "jobs":
            return
        try:
            self._show_run()
        except Exception:  # the browser left; its disconnect removes this panel
            log.debug("could not update Run for client %d", self.client.client_id, exc_info=True)

    def _mode_changed(self) -> None:
        mode = str(self.mode.value)
        if mode not in MODES:
            raise ControlError(f"unknown shape {mode!r}")
        if mode == self.drawing.mode:
            return  # an echo of a change already made (a rectangle select sets "box")
        self.drawing.set_mode(mode)
        if mode == "polyline" and self.kind.value in ("spokes", "raster"):
            self.kind.value = "polyline"
        self._drawing_changed()

    def _edit(self, change: Callable[[], None]) -> None:
        change()
        self._drawing_changed()

    def _clicked(self, event: viser.SceneClickEvent) -> None:
        if not self.draw_active.value:
            return
        self._guarded(lambda: self._add_vertex(event.ray_origin, event.ray_direction))

    def click_through(self, screen_xy: tuple[float, float]) -> bool:
        """A click on a probe of an earlier scan at ``screen_xy`` (0..1 from the top
        left): while drawing, a vertex where the ray through it meets the surface under
        the probe (returns ``True``). The ray is made from the browser's camera, as for
        a box's corners."""
        if not self.draw_active.value:
            return False

        def add() -> None:
            camera = self.client.camera
            origin, d = screen_ray(
                camera.position, camera.wxyz, camera.fov, camera.aspect, screen_xy
            )
            self._add_vertex(tuple(origin), tuple(d))

        self._guarded(add)
        return True

    def _add_vertex(self, origin: Any, direction: Any) -> Pick:
        hit = pick(origin, direction, self.cloud.points(), plane_z_mm=self.plane_z_mm)
        self.drawing.add(hit.xyz_mm)
        self._drawing_changed()
        return hit

    def _rect_selected(self, event: viser.SceneRectSelectEvent) -> None:
        def select_box() -> None:
            camera = self.client.camera
            corners = []
            for screen in (event.screen_min, event.screen_max):
                origin, d = screen_ray(
                    camera.position, camera.wxyz, camera.fov, camera.aspect, screen
                )
                corners.append(
                    pick(tuple(origin), tuple(d), self.cloud.points(), plane_z_mm=self.plane_z_mm)
                )
            self.mode.value = "box"
            self.drawing.set_box(corners[0].xyz_mm, corners[1].xyz_mm)
            self._drawing_changed()

        self._guarded(select_box)

    def _drawing_changed(self) -> None:
        d = self.drawing
        outline = d.outline_mm()
        scene = self.client.scene
        cloud = self.cloud.points()
        with self.client.atomic():
            if d.vertices:
                vertices = np.asarray(d.vertices, dtype=np.float64)
                top = self._tops(cloud, vertices[:, :2], default_mm=0.0)
                lifted = vertices.copy()
                lifted[:, 2] = np.maximum(vertices[:, 2], top) + OVERLAY_LIFT_MM
                scene.add_point_cloud(
                    "/stage/drawing/vertices",
                    points=(lifted * MM).astype(np.float32),
                    colors=VERTEX_RGB,
                    point_size=VERTEX_SIZE_MM * MM,
                    point_shape="circle",
                    precision="float32",
                )
            else:
                scene.add_point_cloud(
                    "/stage/drawing/vertices",
                    points=np.zeros((0, 3), np.float32),
                    colors=VERTEX_RGB,
                )
            if len(outline) >= 2:
                path = _densified(outline, OUTLINE_STEP_MM)
                top = self._tops(cloud, path[:, :2], default_mm=0.0)
                path[:, 2] = np.maximum(path[:, 2], top) + OVERLAY_LIFT_MM
                path *= MM
                segments = np.stack([path[:-1], path[1:]], axis=1).astype(np.float32)
            else:
                segments = np.zeros((0, 2, 3), np.float32)
            scene.add_line_segments(
                "/stage/drawing/outline",
                points=segments,
                colors=VERTEX_RGB,
                thickness=3.0,
                thickness_units="screen",
            )
        n = len(d.vertices)
        if d.mode == "polygon":
            status = (
                "closed"
                if d.closed
                else counted(n, "vertex") + (" · Close it to plan" if n >= 3 else "")
            )
        elif d.mode == "box":
            status = "box ready" if d.ready else "shift-drag a rectangle (or click two corners)"
        else:
            status = counted(n, "vertex") + ("" if n >= 2 else " · at least 2")
        self.drawing_status.content = f"{d.mode}: {status}"
        self._update_preview()

    def _parameters(self) -> PlanParameters:
        used = {key: limit.used for key, limit in self.limits.items()}
        return PlanParameters(
            n_spokes=int(used["spokes"]),
            spoke_step_mm=used["spoke step"],
            margin_mm=used["margin"],
            raster_step_mm=used["raster step"],
            spacing_mm=used["line spacing"],
            offset_mm=used["line offset"],
            budget=int(used["budget"]),
            tolerance_mm=used["tolerance"],
            boundary_class=str(self.boundary_class.value),
        ).checked()

    def _update_preview(self) -> None:
        kind = str(self.kind.value)
        ready = (
            self.drawing.vertices
            if kind == "single"
            else self.drawing.ready and (kind == "polyline") == (self.drawing.mode == "polyline")
        )
        self.preview = None
        self._planned = False
        self._show_run()  # first: Run is never enabled beside a refusal
        self._show_force_warning()
        scene = self.client.scene
        if not ready:
            self.preview_text.content = _what_to_draw(kind)
            scene.add_point_cloud(
                "/stage/preview", points=np.zeros((0, 3), np.float32), colors=PREVIEW_RGB
            )
            return
        try:
            plan = plan_from_drawing(
                kind,
                self.drawing,
                self._parameters(),
                self.controller.workspace,
                classes=tuple(self.controller.state.classes),
                max_probes=self.controller.max_probes,
            )
            settings = self._probe_settings()
            surface = self._drawing_height()
            self.controller.check_limits(plan, settings, surface_z_mm=surface)
        except (ControlError, PlanError, DrawingError) as error:
            self.preview_text.content = f"cannot plan: {error}"
            scene.add_point_cloud(
                "/stage/preview", points=np.zeros((0, 3), np.float32), colors=PREVIEW_RGB
            )
            return
        self.preview = plan
        self.preview_heights = self._target_heights(plan)
        points = np.column_stack([plan.targets, self.preview_heights + OVERLAY_LIFT_MM]) * MM
        scene.add_point_cloud(
            "/stage/preview",
            points=points.astype(np.float32),
            colors=PREVIEW_RGB,
            point_size=1.0 * MM,
            point_shape="circle",
            precision="float32",
        )
        described = self.controller.describe(plan, settings, surface_z_mm=surface)
        if self.force_warning:
            described += f"\n\n**Warning**: {self.force_warning}"
        self.preview_text.content = described
        self._planned = True
        self._show_run()

    def _show_force_warning(self) -> None:
        """Warn, beside the settings and the preview, of settings that would trip the
        force limit on the stiffest sample."""
        try:
            warning = self.controller.force_warning(self._probe_settings())
        except ControlError:
            warning = ""  # the preview says what is wrong with the settings
        self.force_warning = warning
        self.force_note.content = f"**Warning**: {warning}" if warning else ""
        self.force_note.visible = bool(warning)

    def _probe_settings(self) -> ProbeSettings:
        """The probe settings in force (the bench file's, with the panel's values)."""
        return probe_settings(
            self.base_probe,
            depth_limit_mm=self.limits["depth limit"].used,
            force_threshold_n=self.limits["force threshold"].used,
            feed_mm_s=self.limits["feed"].used,
            force_limit_n=self.controller.force_limit_n,
        )

    def _target_heights(self, plan: Plan) -> np.ndarray:
        """(N,) the cloud's top around each of ``plan``'s targets, mm (the drawing's
        height where the cloud has none)."""
        return self._tops(self.cloud.points(), plan.targets, default_mm=self._drawing_height())

    def _tops(self, cloud: np.ndarray | None, xy: np.ndarray, *, default_mm: float) -> np.ndarray:
        """(N,) the top of what is drawn around each of ``xy`` (N, 2) mm: the cloud's
        surface, or the probes and the map over it where a scan was (so a new drawing
        and plan show above an earlier map, not under it), mm."""
        top = surface_heights(cloud, xy, default_mm=default_mm)
        probes, _ = self.controller.state.snapshot()
        if probes:
            marks = np.array([(m.x_mm, m.y_mm, m.z_mm) for m in probes], dtype=np.float64)
            marks[:, 2] += PROBE_TOP_MM
            over = surface_heights(marks, xy, radius_mm=LAYER_RADIUS_MM, default_mm=-np.inf)
            top = np.maximum(top, over)
        return top

    def _drawing_height(self) -> float:
        if not self.drawing.vertices:
            return self.plane_z_mm
        return float(np.median([v[2] for v in self.drawing.vertices]))

    def _run(self) -> None:
        self._update_preview()  # re-plan from the values the server holds now
        plan = self.preview
        if plan is None:
            raise ControlError("nothing to run: draw an ROI or a polyline first")
        settings = self._probe_settings()
        label = str(self.label.value) if self.label.value else None
        job_id = self.controller.run_scan(
            plan,
            settings,
            label=label,
            z_mm=self._drawing_height(),
            target_z_mm=self.preview_heights,
        )
        self.client.add_notification(
            "Scan queued",
            f"job {job_id}: {counted(plan.probe_count, 'probe')}",
            auto_close_seconds=4.0,
        )

    def remove(self) -> None:
        """Take the controls away (the operator left or logged out)."""
        self._unsubscribe()
        for folder in [*self.pinned_controls, self._own_panel, *self.folders]:
            if folder is None:
                continue
            try:
                folder.remove()
            except Exception:
                pass


def _densified(path_mm: np.ndarray, step_mm: float) -> np.ndarray:
    """``path_mm`` (N, 3) with points added so no segment is longer than ``step_mm``."""
    path = np.asarray(path_mm, dtype=np.float64)
    out = [path[:1]]
    for a, b in itertools.pairwise(path):
        n = max(1, int(np.ceil(np.linalg.norm(b[:2] - a[:2]) / step_mm)))
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        out.append(a + (b - a) * t)
    return np.concatenate(out)


def _what_to_draw(kind: str) -> str:
    return {
        "spokes": "draw and close a polygon (or shift-drag a box) around the region",
        "raster": "draw and close a polygon (or shift-drag a box) to raster",
        "polyline": "choose Shape: polyline and click along the line",
        "single": "click the point to probe",
        "active": "draw and close a polygon (or shift-drag a box) where the boundary is",
    }.get(kind, "choose a plan")
