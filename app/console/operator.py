"""The operator's controls, built in the operator's own ``client.gui`` and
``client.scene`` once they entered the token: E-stop, home, calibrate; drawing an ROI
or polyline by clicking on the cloud; plan and probe parameters with a live preview;
run, pause, resume, cancel.

Each control reads its values on the server and passes them through the controller's
checks; a refusal becomes a notification in the operator's browser. Nothing here is in
the shared scene or GUI, so observers never get these controls.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from analysis.planning import Plan, PlanError
from app.console.control import (
    PLAN_KINDS,
    ControlError,
    Controller,
    PlanParameters,
    plan_from_drawing,
    probe_settings,
)
from app.console.drawing import MODES, Drawing, DrawingError
from app.console.picking import Pick, PickError, pick, screen_ray
from hardware.interfaces import ProbeSettings

log = logging.getLogger(__name__)
MM = 0.001
VERTEX_RGB = (255, 200, 0)
PREVIEW_RGB = (255, 230, 120)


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
    ) -> None:
        self.client = client
        self.controller = controller
        self.cloud = cloud
        self.plane_z_mm = plane_z_mm
        self.base_probe = base_probe or ProbeSettings()
        self.drawing = Drawing()
        self.preview: Plan | None = None
        self._lock = threading.RLock()  # a control's handler may set another control
        gui = client.gui
        self.folders: list[Any] = []

        bench = gui.add_folder("Bench", order=-10)
        self.folders.append(bench)
        with bench:
            self.estop_button = gui.add_button(
                "E-STOP", color="red", hint="stops the bench at once and latches an alarm"
            )
            self.home_button = gui.add_button("Home", hint="clears a latched alarm and homes")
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
        with plan:
            self.kind = gui.add_dropdown("Plan", options=list(PLAN_KINDS), initial_value="spokes")
            self.n_spokes = gui.add_number("Spokes", 8, min=2, max=64, step=1)
            self.spoke_step = gui.add_number("Spoke step (mm)", 2.0, min=0.1, max=50.0, step=0.1)
            self.margin = gui.add_number("Margin (mm)", 3.0, min=0.0, max=50.0, step=0.5)
            self.raster_step = gui.add_number("Raster step (mm)", 2.0, min=0.1, max=50.0, step=0.1)
            self.spacing = gui.add_number("Line spacing (mm)", 2.0, min=0.1, max=50.0, step=0.1)
            self.offset = gui.add_number("Line offset (mm)", 0.0, min=0.0, max=20.0, step=0.5)
            classes = list(controller.state.classes)
            self.boundary_class = gui.add_dropdown(
                "Boundary of", options=classes or ["(no classifier)"], hint="active search"
            )
            self.budget = gui.add_number("Budget (probes)", 60, min=3, max=2000, step=1)
            self.tolerance = gui.add_number(
                "Tolerance (mm)", 0.0, min=0.0, max=20.0, step=0.1, hint="0: use the budget"
            )
            self.label = gui.add_text("Label (for training)", initial_value="")
            self.preview_text = gui.add_markdown("draw an ROI to see the plan")
            self.run_button = gui.add_button("Run", color="green", disabled=True)

        probe = gui.add_folder("Probe settings", order=-7, expand_by_default=False)
        self.folders.append(probe)
        with probe:
            self.depth_limit = gui.add_number(
                "Depth limit (mm)", self.base_probe.depth_limit_mm, min=0.1, max=40.0, step=0.1
            )
            self.force_threshold = gui.add_number(
                "Force threshold (N)", self.base_probe.force_threshold_n, min=0.1, step=0.1
            )
            self.feed = gui.add_number(
                "Feed (mm/s)", self.base_probe.feed_mm_s, min=0.05, max=10.0, step=0.05
            )

        job = gui.add_folder("Job", order=-6)
        self.folders.append(job)
        with job:
            self.pause_button = gui.add_button("Pause")
            self.resume_button = gui.add_button("Resume")
            self.cancel_button = gui.add_button(
                "Cancel", hint="cancels the running and queued jobs"
            )

        self._wire()

    # -- wiring --------------------------------------------------------------------------

    def _wire(self) -> None:
        self._on(self.estop_button, self._estop)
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
                "Failed", f"{type(error).__name__}: {error}", color="red", auto_close_seconds=12.0
            )

    def _notify_job(self, what: str, job_id: int) -> None:
        self.client.add_notification(what, f"job {job_id}", auto_close_seconds=4.0)

    # -- actions -------------------------------------------------------------------------

    def _estop(self) -> None:
        self.controller.estop()
        self.client.add_notification(
            "E-stop",
            "The bench stopped and latched an alarm. Check the sample and the tool, then "
            "press Home to clear the alarm and re-home before going on.",
            color="red",
        )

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
        with self.client.atomic():
            if len(outline):
                scene.add_point_cloud(
                    "/stage/drawing/vertices",
                    points=(np.asarray(d.vertices) * MM).astype(np.float32),
                    colors=VERTEX_RGB,
                    point_size=1.6 * MM,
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
                lifted = outline * MM + np.array([0.0, 0.0, 0.3 * MM])
                segments = np.stack([lifted[:-1], lifted[1:]], axis=1).astype(np.float32)
            else:
                segments = np.zeros((0, 2, 3), np.float32)
            scene.add_line_segments(
                "/stage/drawing/outline",
                points=segments,
                colors=VERTEX_RGB,
                thickness=2.5,
                thickness_units="screen",
            )
        n = len(d.vertices)
        if d.mode == "polygon":
            status = (
                "closed"
                if d.closed
                else f"{n} vertices" + (" · Close it to plan" if n >= 3 else "")
            )
        elif d.mode == "box":
            status = "box ready" if d.ready else "shift-drag a rectangle (or click two corners)"
        else:
            status = f"{n} vertices" + ("" if n >= 2 else " · at least 2")
        self.drawing_status.content = f"{d.mode}: {status}"
        self._update_preview()

    def _parameters(self) -> PlanParameters:
        def number(handle: Any, name: str) -> float:
            try:
                return float(handle.value)
            except (TypeError, ValueError):
                raise ControlError(f"{name} must be a number, got {handle.value!r}") from None

        return PlanParameters(
            n_spokes=int(number(self.n_spokes, "spokes")),
            spoke_step_mm=number(self.spoke_step, "spoke step"),
            margin_mm=number(self.margin, "margin"),
            raster_step_mm=number(self.raster_step, "raster step"),
            spacing_mm=number(self.spacing, "line spacing"),
            offset_mm=number(self.offset, "line offset"),
            budget=int(number(self.budget, "budget")),
            tolerance_mm=number(self.tolerance, "tolerance"),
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
        self.run_button.disabled = True  # first: Run is never enabled beside a refusal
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
            self.controller.check_limits(plan)
        except (ControlError, PlanError, DrawingError) as error:
            self.preview_text.content = f"cannot plan: {error}"
            scene.add_point_cloud(
                "/stage/preview", points=np.zeros((0, 3), np.float32), colors=PREVIEW_RGB
            )
            return
        self.preview = plan
        z = self._drawing_height()
        points = np.column_stack([plan.targets, np.full(plan.probe_count, z + 0.4)]) * MM
        scene.add_point_cloud(
            "/stage/preview",
            points=points.astype(np.float32),
            colors=PREVIEW_RGB,
            point_size=0.8 * MM,
            point_shape="circle",
            precision="float32",
        )
        self.preview_text.content = self.controller.describe(plan)
        self.run_button.disabled = False

    def _drawing_height(self) -> float:
        if not self.drawing.vertices:
            return self.plane_z_mm
        return float(np.median([v[2] for v in self.drawing.vertices]))

    def _run(self) -> None:
        self._update_preview()  # re-plan from the values the server holds now
        plan = self.preview
        if plan is None:
            raise ControlError("nothing to run: draw an ROI or a polyline first")
        settings = probe_settings(
            self.base_probe,
            depth_limit_mm=self.depth_limit.value,
            force_threshold_n=self.force_threshold.value,
            feed_mm_s=self.feed.value,
            force_limit_n=self.controller.force_limit_n,
        )
        label = str(self.label.value) if self.label.value else None
        job_id = self.controller.run_scan(plan, settings, label=label, z_mm=self._drawing_height())
        self.client.add_notification(
            "Scan queued", f"job {job_id}: {plan.probe_count} probes", auto_close_seconds=4.0
        )

    def remove(self) -> None:
        """Take the controls away (the operator left or logged out)."""
        for folder in self.folders:
            try:
                folder.remove()
            except Exception:
                pass


def _what_to_draw(kind: str) -> str:
    return {
        "spokes": "draw and close a polygon (or shift-drag a box) around the region",
        "raster": "draw and close a polygon (or shift-drag a box) to raster",
        "polyline": "choose Shape: polyline and click along the line",
        "single": "click the point to probe",
        "active": "draw and close a polygon (or shift-drag a box) where the boundary is",
    }.get(kind, "choose a plan")
