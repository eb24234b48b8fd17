"""Reviewing past sessions in the console: a per-browser Sessions panel that opens a
session, scrubs it by probe or by time (with play and speed), shows the scene as it was
(probes, map, boundary, keyframe cloud, tool), and re-classifies it with another model
to compare maps side by side.

Each reviewer has their own timeline position, drawn into their own client scene by
the same ``ClientView`` that draws the live scan; review never touches the bench and
needs no token. Sessions and models are chosen from lists the server made, so a
browser cannot name a file. The lists are made again every few seconds (and when
Open is pressed), so a session recorded while the page is open shows up in it.

The keyframe cloud is cut to the same stage-frame box as the live cloud
(``analysis.geometry.stage_crop_box_mm`` of the session's stage travel), so the tool's
body, its bracket and what lies off the table are left out in review as they are live.

One module because the Sessions panel, the timeline and the re-classification share
one reviewer's state per browser, and each redraws what the others changed.
"""

from __future__ import annotations

import html
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import viser

from analysis.geometry import Cloud, CloudProjector, stage_crop_box_mm, voxel_decimate
from analysis.models import ModelError
from app.console.model_shelf import ModelShelf
from app.console.views import ClientView
from app.recording.bus import ProbeClassified
from app.recording.probability_colours import probability_cmap
from app.recording.replay import Moment, SessionTimeline
from app.recording.scan_state import ProbeMark, ScanState
from app.recording.session import DB_NAME, SessionError, SessionReader, session_in_use
from hardware.interfaces import RgbdFrame

log = logging.getLogger(__name__)
MM = 0.001
SPEEDS = ("1x", "2x", "5x", "10x", "50x")
RELIST_S = 3.0
"""How often a Sessions panel lists the folder again, s."""
NO_SESSIONS = "(none)"
UNCLASSIFIED_HINT = (
    "not classified: pick a model under **Re-classify with** and press "
    "**Re-classify and compare** to colour the probes"
)
NO_MODEL_HINT = (
    "not classified, and no model is offered here: put a trained model (.skops) in the "
    "sessions folder, or start `delineate review` with `--model FILE`"
)

ToolMask = Callable[[npt.NDArray[np.float32], tuple[float, float, float]], npt.NDArray[np.bool_]]
"""``mask(points_mm, tool_tip_mm) -> keep``: which points (N, 3) (stage frame, mm) of a
camera cloud are not the tool itself, given where the tool tip was (x, y, z, stage
frame, mm); ``keep`` is (N,) bool. The live feed's tool mask, applied in review."""


def keyframe_crop_box_mm(
    frame: RgbdFrame,
    stage_from_camera: npt.NDArray[np.floating],
    travel_mm: tuple[float | None, float | None, float | None],
) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """The stage-frame box (lower, upper corner; mm) a keyframe's cloud is cropped to:
    the live crop (``stage_crop_box_mm``) of the session's stage travel (X, Y, Z, mm).
    An axis whose travel the session does not tell keeps the keyframe's own extent on
    it. ``None`` when the keyframe has no valid depth at all."""
    lower, upper = stage_crop_box_mm(tuple(t if t is not None else 1.0 for t in travel_mm))
    if all(t is not None for t in travel_mm):
        return lower, upper
    points = CloudProjector(frame.intrinsics, stage_from_camera).points(frame.depth_mm).points_mm
    if len(points) == 0:
        return None
    low, high = points.min(axis=0).astype(float), points.max(axis=0).astype(float)
    lo, hi = list(lower), list(upper)
    for axis, travel in enumerate(travel_mm):
        if travel is None:  # a little wider than the points, so none is cut by rounding
            lo[axis], hi[axis] = float(low[axis]) - 1.0, float(high[axis]) + 1.0
    return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])


def keyframe_cloud(
    frame: RgbdFrame,
    stage_from_camera: npt.NDArray[np.floating],
    travel_mm: tuple[float | None, float | None, float | None],
    *,
    voxel_mm: float = 1.5,
    tool_mm: tuple[float, float, float] | None = None,
    tool_mask: ToolMask | None = None,
) -> Cloud:
    """A stored keyframe as the live feed makes a frame: deprojected into the stage
    frame (``stage_from_camera`` 4x4, mm) with holes (zero depth) left out, cropped to
    ``keyframe_crop_box_mm`` of the stage travel (X, Y, Z, mm), the tool masked out
    (``tool_mask``, when the tool tip's position ``tool_mm`` at the frame's time is
    known) and decimated to one point per ``voxel_mm`` cube. Points (N, 3) float32 mm,
    colours (N, 3) uint8."""
    box = keyframe_crop_box_mm(frame, stage_from_camera, travel_mm)
    if box is None:
        return Cloud(np.zeros((0, 3), np.float32), np.zeros(0, np.intp), np.zeros((0, 3), np.uint8))
    projector = CloudProjector(frame.intrinsics, stage_from_camera, crop_box_mm=box)
    cloud = projector.points(frame.depth_mm, frame.color)
    if tool_mask is not None and tool_mm is not None and len(cloud):
        keep = np.asarray(tool_mask(cloud.points_mm, tool_mm), dtype=bool)
        colors = cloud.colors[keep] if cloud.colors is not None else None
        cloud = Cloud(cloud.points_mm[keep], cloud.pixels[keep], colors)
    return voxel_decimate(cloud, voxel_mm)


class Timelines:
    """Open timelines shared by every reviewer (one reader per session), the clouds
    of their keyframes (a few kept) and the catalogue of session folders.
    ``tool_mask``: the live feed's tool mask, applied to a keyframe whose session
    recorded where the tool was (see ``ToolMask``)."""

    def __init__(self, max_clouds: int = 6, *, tool_mask: ToolMask | None = None) -> None:
        self._timelines: dict[Path, SessionTimeline] = {}
        self._clouds: OrderedDict[tuple[object, ...], tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._max_clouds = max_clouds
        self.tool_mask = tool_mask
        self.catalog = SessionCatalog()
        self._lock = threading.Lock()

    def open(self, directory: Path) -> SessionTimeline:
        """The timeline of ``directory`` (refreshed if already open); ``SessionError``
        when it is missing, foreign or corrupt."""
        directory = Path(directory).resolve()
        with self._lock:
            timeline = self._timelines.get(directory)
        if timeline is not None:
            timeline.refresh()
            return timeline
        timeline = SessionTimeline(directory)
        with self._lock:
            self._timelines.setdefault(directory, timeline)
            return self._timelines[directory]

    def cloud(
        self,
        timeline: SessionTimeline,
        keyframe_id: int,
        voxel_mm: float = 1.5,
        *,
        tool_mm: tuple[float, float, float] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """A keyframe's stage-frame cloud, cropped as the live one is (``keyframe_cloud``
        with the session's stage travel): points (N, 3) float32 mm and colours (N, 3)
        uint8. ``tool_mm``: the tool tip (stage frame, mm) when the frame was taken, for
        the tool mask."""
        tool = tool_mm if self.tool_mask is not None else None
        key = (timeline.directory, keyframe_id, voxel_mm, tool)
        with self._lock:
            if key in self._clouds:
                self._clouds.move_to_end(key)
                return self._clouds[key]
        frame, transform = timeline.keyframe(keyframe_id)
        cloud = keyframe_cloud(
            frame,
            transform,
            timeline.travel_mm,
            voxel_mm=voxel_mm,
            tool_mm=tool,
            tool_mask=self.tool_mask,
        )
        colours = cloud.colors if cloud.colors is not None else np.zeros((len(cloud), 3))
        result = (np.asarray(cloud.points_mm, np.float32), np.asarray(colours, np.uint8))
        with self._lock:
            self._clouds[key] = result
            while len(self._clouds) > self._max_clouds:
                self._clouds.popitem(last=False)
        return result

    def close(self) -> None:
        with self._lock:
            for timeline in self._timelines.values():
                timeline.close()
            self._timelines.clear()


@dataclass(frozen=True)
class Reclassified:
    """A model's predictions for the probes of a session that was recorded without
    any: they colour the probes in review as a recorded classification would."""

    model_name: str
    predictions: dict[int, tuple[dict[str, float], str]]
    """Probabilities and predicted class by stored probe id."""


class ReviewPanel:
    """One browser's Sessions panel. ``sessions()`` lists the session directories to
    offer (called again every ``relist_s`` seconds, and when Open is pressed; ``0``:
    only then)."""

    def __init__(
        self,
        client: viser.ClientHandle,
        view: ClientView,
        timelines: Timelines,
        *,
        sessions: Callable[[], list[Path]],
        models: ModelShelf | None = None,
        live_state: ScanState | None = None,
        live_cloud: Callable[[bool], None] | None = None,
        order: float = 30.0,
        relist_s: float = RELIST_S,
    ) -> None:
        self.client = client
        self.view = view
        self.timelines = timelines
        self.sessions = sessions
        self.models = models
        self.live_state = live_state
        self.live_cloud = live_cloud
        """Shows (``True``) or hides this browser's live cloud (``None``: it has none)."""
        self.timeline: SessionTimeline | None = None
        self.moment: Moment | None = None
        self.reclassified: Reclassified | None = None
        """Set by re-classifying a session recorded without a classifier."""
        self._live_loaders = (view.load_clip, view.load_trace)
        """The view's own recording loaders, given back with the live scan."""
        self._lock = threading.RLock()
        self._syncing = False
        self._playing = threading.Event()
        self._closed = threading.Event()
        self._choices: dict[str, Path] = {}
        self._model_choices: dict[str, Path] = {}
        self._shown_cloud: tuple[object, ...] | None = None
        gui = client.gui
        self.folder = gui.add_folder("Sessions", order=order)
        with self.folder:
            self.session_dropdown = gui.add_dropdown("Session", options=[NO_SESSIONS])
            self.open_button = gui.add_button("Open")
            self.live_button = gui.add_button("Back to live", visible=live_state is not None)
            self.info = gui.add_markdown("pick a recorded session to review it")
            self.probe_slider = gui.add_slider(
                "Probe", min=0, max=1, step=1, initial_value=0, disabled=True
            )
            self.time_slider = gui.add_slider(
                "Time (s)", min=0.0, max=1.0, step=0.1, initial_value=0.0, disabled=True
            )
            self.play = gui.add_checkbox("Play", initial_value=False, disabled=True)
            self.speed = gui.add_dropdown("Speed", options=list(SPEEDS), initial_value="5x")
            self.model_dropdown = gui.add_dropdown("Re-classify with", options=["(none)"])
            self.reclassify_button = gui.add_button("Re-classify and compare", disabled=True)
            self.comparison = gui.add_image(np.full((8, 8, 3), 255, np.uint8), visible=False)
        self._guarded(self.list_sessions)
        self._stop_listening = (
            models.on_change(lambda: self._guarded(self.list_sessions)) if models else None
        )
        self.open_button.on_click(lambda _e: self._guarded(self._open_selected))
        self.live_button.on_click(lambda _e: self._guarded(self.back_to_live))
        self.probe_slider.on_update(lambda _e: self._guarded(self._probe_moved))
        self.time_slider.on_update(lambda _e: self._guarded(self._time_moved))
        self.play.on_update(lambda _e: self._guarded(self._play_changed))
        self.reclassify_button.on_click(lambda _e: self._guarded(self._reclassify))
        self.relist_s = relist_s
        if relist_s > 0:
            threading.Thread(target=self._run_listing, name="review-list", daemon=True).start()

    # -- choosing ------------------------------------------------------------------------

    def list_sessions(self) -> None:
        """Offer the sessions (and models) the server can see now, labelled with when
        they were made and their probe count; what this browser picked stays picked.
        The browser is sent the lists only when they changed."""
        choices = self.timelines.catalog.labels(self.sessions())
        model_choices = {p.name: p for p in self.models()} if self.models else {}
        with self._lock:
            previous, self._choices = self._choices, choices
            _offer(self.session_dropdown, choices, previous)
            previous, self._model_choices = self._model_choices, model_choices
            _offer(self.model_dropdown, model_choices, previous)
            if self.timeline is not None:
                self.reclassify_button.disabled = not model_choices
                if self.moment is not None and bool(previous) != bool(model_choices):
                    self.info.content = self._info_text(self.timeline, self.moment)

    def chosen(self) -> Path | None:
        """The session picked in this browser's list (``None``: none offered)."""
        with self._lock:
            return self._choices.get(str(self.session_dropdown.value))

    def _run_listing(self) -> None:
        while not self._closed.wait(self.relist_s):
            try:
                self.list_sessions()
            except Exception:  # a folder that went away: say so, keep listing
                log.exception("listing the sessions failed")

    def _guarded(self, action: Callable[[], None]) -> None:
        try:
            with self._lock:
                action()
        except SessionError as error:
            self.client.add_notification("Cannot open the session", str(error), color="red")
        except ModelError as error:
            self.client.add_notification("Cannot use the model", str(error), color="red")
        except Exception as error:
            log.exception("review action failed")
            self.client.add_notification(
                "Review failed",
                f"an internal error ({type(error).__name__}: {error}); the log has the details",
                color="red",
            )

    def _open_selected(self) -> None:
        self.list_sessions()
        choice = str(self.session_dropdown.value)
        path = self._choices.get(choice)
        if path is None:
            raise SessionError(f"no session called {choice!r} here; pick one from the list")
        self.open(path)

    def open(self, directory: Path) -> None:
        """Review ``directory`` from its end (every probe shown)."""
        timeline = self.timelines.open(directory)
        if timeline is not self.timeline:
            self.reclassified = None
            self.comparison.visible = False
        self.timeline = timeline
        label = next(
            (k for k, v in self._choices.items() if v.resolve() == timeline.directory), None
        )
        if label is not None:
            self.session_dropdown.value = label
        n = timeline.probe_count
        self._syncing = True
        try:
            self.probe_slider.max = max(1, n)
            self.probe_slider.value = n
            self.probe_slider.disabled = False
            self.time_slider.max = max(0.1, round(timeline.duration_s, 1))
            self.time_slider.value = self.time_slider.max
            self.time_slider.disabled = False
        finally:
            self._syncing = False
        self.play.disabled = False
        self.reclassify_button.disabled = not self._model_choices
        self.show(timeline.event_count)

    # -- scrubbing -----------------------------------------------------------------------

    def _probe_moved(self) -> None:
        if self._syncing or self.timeline is None:
            return
        k = int(round(float(self.probe_slider.value)))
        self.show(self.timeline.position_of_probe(k))

    def _time_moved(self) -> None:
        if self._syncing or self.timeline is None:
            return
        self.show(self.timeline.position_at(float(self.time_slider.value)))

    def show(self, position: int) -> Moment:
        """Draw the scan as it was after ``position`` events."""
        timeline = self.timeline
        if timeline is None:
            raise SessionError("open a session first")
        moment = timeline.moment(position)
        if self.reclassified is not None:
            _apply_predictions(moment.state, self.reclassified)
        self.moment = moment
        self.view.set_state(moment.state, load_clip=timeline.clip, load_trace=timeline.trace)
        self.view.set_reviewing(True)
        self._syncing = True
        try:
            self.probe_slider.value = moment.probes
        finally:
            self._syncing = False
        self._set_time_slider(moment.time_s)
        self._draw_scene(timeline, moment)
        self.info.content = self._info_text(timeline, moment)
        return moment

    def _info_text(self, timeline: SessionTimeline, moment: Moment) -> str:
        meta = timeline.meta
        return (
            f"**{html.escape(timeline.directory.name)}** ({meta.get('bench', '?')}"
            + (f", scene {meta['scene']}" if meta.get("scene") else "")
            + f"): {moment.probes} of {timeline.probe_count} probes, "
            f"{moment.time_s:.1f} of {timeline.duration_s:.1f} s"
            + self._classification_note(timeline)
        )

    def _classification_note(self, timeline: SessionTimeline) -> str:
        """What colours the probes, said plainly when nothing recorded does."""
        if self.reclassified is not None:
            return (
                f"\n\ncoloured by **{html.escape(self.reclassified.model_name)}**, "
                "re-classified here (the session was recorded without a classifier)"
            )
        if timeline.classified or timeline.probe_count == 0:
            return ""
        return "\n\n" + (UNCLASSIFIED_HINT if self._model_choices else NO_MODEL_HINT)

    def _draw_scene(self, timeline: SessionTimeline, moment: Moment) -> None:
        scene = self.client.scene
        cloud_key = (timeline.directory, moment.keyframe_id, moment.keyframe_tool_mm)
        cloud = None
        if cloud_key != self._shown_cloud and moment.keyframe_id is not None:
            cloud = self.timelines.cloud(
                timeline, moment.keyframe_id, tool_mm=moment.keyframe_tool_mm
            )
        with self.client.atomic():
            if cloud_key != self._shown_cloud:  # a new keyframe (or none): send it once
                # Hide the live cloud and tool in this browser while it reviews.
                if self.live_cloud is not None:
                    self.live_cloud(False)
                if cloud is not None:
                    points, colours = cloud
                    scene.add_point_cloud(
                        "/stage/review_cloud",
                        points=points * np.float32(MM),
                        colors=colours,
                        point_size=1.5 * MM,
                        point_shape="square",
                        precision="float16",
                    )
                else:
                    scene.add_point_cloud(
                        "/stage/review_cloud",
                        points=np.zeros((0, 3), np.float32),
                        colors=(0, 0, 0),
                    )
                self._shown_cloud = cloud_key
            if moment.tool_xy_mm is None:
                self._remove_node("/stage/review_tool")
            else:
                x, y = moment.tool_xy_mm
                current = moment.state.current_job()
                z = moment.state.plan_height(current.id) if current is not None else 0.0
                scene.add_icosphere(
                    "/stage/review_tool",
                    radius=1.2 * MM,
                    color=(176, 178, 184),
                    position=(x * MM, y * MM, (z + 6.0) * MM),
                )

    def back_to_live(self) -> None:
        """Leave review: the live scan again."""
        self._playing.clear()
        self.play.value = False
        if self.live_state is None:
            return
        self.timeline, self.moment, self.reclassified = None, None, None
        self._shown_cloud = None
        for name in ("/stage/review_cloud", "/stage/review_tool"):
            self._remove_node(name)
        if self.live_cloud is not None:
            self.live_cloud(True)
        # The live scan's own loaders: the reviewed session's reader would look a live
        # probe's id up in the wrong session (another probe's sound, or none).
        load_clip, load_trace = self._live_loaders
        self.view.set_state(self.live_state, load_clip=load_clip, load_trace=load_trace)
        self.view.set_reviewing(False)
        self.probe_slider.disabled = self.time_slider.disabled = self.play.disabled = True
        self.info.content = "showing the live scan"

    def close(self) -> None:
        """Stop playing (the browser left)."""
        if self._stop_listening is not None:
            self._stop_listening()
        self._closed.set()
        self._playing.clear()

    def _remove_node(self, name: str) -> None:
        handle = self.client.scene._handle_from_node_name.get(name)
        if handle is not None:
            handle.remove()

    # -- playing -------------------------------------------------------------------------

    def _play_changed(self) -> None:
        if self.play.value and self.timeline is not None:
            if not self._playing.is_set():
                self._playing.set()
                threading.Thread(target=self._run_play, name="review-play", daemon=True).start()
        else:
            self._playing.clear()

    def _run_play(self) -> None:
        period = 0.25
        # The playhead runs on its own: a moment's time is its last event's, so stepping
        # from the moment shown would never cross a gap between events longer than a
        # step. Scrubbing while playing moves the playhead to where the reviewer went.
        playhead = self.moment.time_s if self.moment else 0.0
        shown = self.moment
        while self._playing.is_set() and not self._closed.is_set():
            timeline = self.timeline
            if timeline is None:
                break
            speed = (
                float(str(self.speed.value).rstrip("x")) if str(self.speed.value) in SPEEDS else 1.0
            )
            with self._lock:
                if self.moment is not shown:  # the reviewer scrubbed
                    playhead = self.moment.time_s if self.moment else 0.0
                playhead += period * speed
                if playhead > timeline.duration_s:
                    self.show(timeline.event_count)
                    self._playing.clear()
                    self.play.value = False
                    break
                position = timeline.position_at(playhead)
                if self.moment is None or position != self.moment.events:
                    self.show(position)
                self._set_time_slider(playhead)
                shown = self.moment
            self._closed.wait(period)

    def _set_time_slider(self, time_s: float) -> None:
        self._syncing = True
        try:
            self.time_slider.value = min(self.time_slider.max, round(time_s, 1))
        finally:
            self._syncing = False

    # -- re-classifying ------------------------------------------------------------------

    def _reclassify(self) -> None:
        """Classify the probes shown with the chosen model and show both maps side by
        side; a session recorded without a classifier is coloured by it from then on."""
        timeline = self.timeline
        if timeline is None or self.moment is None:
            raise SessionError("open a session first")
        choice = str(self.model_dropdown.value)
        path = self._model_choices.get(choice)
        if path is None:
            raise SessionError(f"no model called {choice!r} here; pick one from the list")
        if self.models is None:
            raise SessionError("this review offers no models")
        model = self.models.load(path)
        recorded = timeline.moment(self.moment.events).state  # without any re-classifying
        probes, jobs = recorded.snapshot()
        scored = ScanState(classes=tuple(model.classes))
        for job in jobs.values():
            scored.job_planned(job.id, job.kind, job.plan, z_mm=job.plan_z_mm)
        usable = [m for m in probes if m.features]
        if not usable:
            raise SessionError("no probe of this session has features to classify")
        for mark, p in zip(usable, _predict(model, usable)):
            scored.add_probe(replace(mark, probabilities=p, predicted=max(p, key=p.__getitem__)))
        cls = self.view.colour_class() or model.classes[0]
        if cls not in model.classes:
            cls = model.classes[0]
        self.comparison.image = comparison_image(recorded, scored, cls, path.name)
        self.comparison.visible = True
        if not timeline.classified:
            every, _ = timeline.moment(timeline.event_count).state.snapshot()
            marks = [m for m in every if m.features and m.probe_id is not None]
            self.reclassified = Reclassified(
                path.name,
                {
                    int(m.probe_id): (p, max(p, key=p.__getitem__))
                    for m, p in zip(marks, _predict(model, marks))
                    if m.probe_id is not None
                },
            )
            self.show(self.moment.events)


def _predict(model: object, marks: list[ProbeMark]) -> list[dict[str, float]]:
    """The model's class probabilities for each probe (by its features)."""
    if not marks:
        return []
    classes = list(model.classes)  # type: ignore[attr-defined]
    table = model.predict_proba([m.features for m in marks])  # type: ignore[attr-defined]
    return [{c: float(v) for c, v in zip(classes, row)} for row in table]


def _apply_predictions(state: ScanState, reclassified: Reclassified) -> None:
    """Colour ``state``'s probes by a re-classification, as recorded predictions would."""
    probes, _ = state.snapshot()
    for mark in probes:
        if mark.probe_id is None or mark.probe_id not in reclassified.predictions:
            continue
        probabilities, predicted = reclassified.predictions[mark.probe_id]
        state.apply(
            ProbeClassified(0.0, mark.job_id, mark.index, probabilities, predicted, mark.probe_id)
        )


def _offer(
    dropdown: viser.GuiDropdownHandle[str], choices: dict[str, Path], previous: dict[str, Path]
) -> None:
    """Show ``choices`` (label -> path) in ``dropdown`` if they changed, keeping the path
    that was picked (under its new label)."""
    options = tuple(choices) or (NO_SESSIONS,)
    if tuple(dropdown.options) == options:
        return
    picked = previous.get(str(dropdown.value))
    dropdown.options = options  # viser picks the first option if the value is gone
    label = next((k for k, v in choices.items() if v == picked), None)
    if label is not None:
        dropdown.value = label


def comparison_image(
    before: ScanState, after: ScanState, class_name: str, model_name: str
) -> np.ndarray:
    """Two probability maps of ``class_name`` side by side (as recorded, re-classified),
    with their 0.5 boundaries, as an RGB image."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(6.4, 3.2), dpi=100, sharex=True, sharey=True)
    for ax, state, title in ((axes[0], before, "as recorded"), (axes[1], after, model_name)):
        pmap = state.probability_map(class_name)
        ax.set_title(f"P({class_name}): {title}", fontsize=8)
        probes, _ = state.snapshot()
        if pmap is not None:
            g = pmap.grid
            ax.imshow(
                g.values,
                origin="lower",
                extent=(g.x_mm[0], g.x_mm[-1], g.y_mm[0], g.y_mm[-1]),
                cmap=probability_cmap(),
                vmin=0,
                vmax=1,
            )
            for line in pmap.boundary_mm:
                ax.plot(line[:, 0], line[:, 1], "k-", lw=1)
        xy = np.array([(m.x_mm, m.y_mm) for m in probes]) if probes else np.zeros((0, 2))
        ax.plot(xy[:, 0], xy[:, 1], "k.", ms=1.5)
        ax.set_xlabel("x (mm)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_aspect("equal")
    axes[0].set_ylabel("y (mm)", fontsize=7)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    import matplotlib.image

    return (
        matplotlib.image.imread(io.BytesIO(buffer.getvalue()), format="png")[..., :3] * 255
    ).astype(np.uint8)


def _is_session(path: Path) -> bool:
    try:
        return (path / DB_NAME).is_file()
    except OSError:  # a folder this process may not look into
        return False


def _mtime(path: Path) -> float:
    try:
        return (path / DB_NAME).stat().st_mtime
    except OSError:
        return 0.0


def list_session_dirs(parent: Path, *, depth: int = 2, max_folders: int = 2000) -> list[Path]:
    """The session directories in ``parent``, newest (last written) first: its
    sub-folders that hold a ``session.sqlite``, and those of its sub-folders down to
    ``depth`` levels (``runs/2024-06/tpu`` with ``depth=2``); a session's own folder is
    not searched. Hidden folders are skipped, and so is what cannot be read; at most
    ``max_folders`` folders are looked into, so a wide parent (a home folder) stays
    cheap to list every few seconds."""
    parent = Path(parent)
    found: list[Path] = []
    frontier = [(parent, 1)]
    seen: set[tuple[int, int]] = set()
    looked = 0
    while frontier and looked < max_folders:
        folder, level = frontier.pop(0)
        looked += 1
        try:
            info = folder.stat()
            if (info.st_dev, info.st_ino) in seen:  # a symlink loop
                continue
            seen.add((info.st_dev, info.st_ino))
            entries = sorted(folder.iterdir())
        except OSError:
            continue
        for entry in entries:
            if entry.name.startswith("."):
                continue
            try:
                if not entry.is_dir():
                    continue
            except OSError:
                continue
            if _is_session(entry):
                found.append(entry)
            elif level < depth:
                frontier.append((entry, level + 1))
    return sorted(found, key=_mtime, reverse=True)


@dataclass(frozen=True)
class SessionSummary:
    """What the Sessions list says of one session."""

    path: Path
    created_s: float | None
    """When it was created (wall clock, s since the epoch)."""
    probes: int | None
    recording: bool
    """A process has it open for writing now (its probe count is still growing)."""
    problem: str | None = None
    """Why it cannot be read (it is still listed: opening it says why)."""

    def label(self, name: str) -> str:
        """``name · 2025-01-31 14:05 · 25 probes`` (or ``recording now``, or
        ``cannot be read``)."""
        parts = [name]
        if self.created_s is not None:
            parts.append(time.strftime("%Y-%m-%d %H:%M", time.localtime(self.created_s)))
        if self.problem is not None:
            parts.append("cannot be read")
        elif self.recording:
            parts.append("recording now")
        elif self.probes is not None:
            parts.append(f"{self.probes} probe" + ("" if self.probes == 1 else "s"))
        return " · ".join(parts)


def _stamp(path: Path) -> tuple[int, int]:
    try:
        info = path.stat()
    except OSError:
        return (0, 0)
    return (info.st_mtime_ns, info.st_size)


class SessionCatalog:
    """Summaries of session directories for the Sessions list, each read again only
    when its files change, so listing every few seconds costs two ``stat`` calls per
    session. Whether a session is being recorded is asked again when its files change,
    else every ``recheck_s`` seconds (the question takes the session's lock for a moment,
    which ``Session.open`` would find taken). Thread-safe."""

    def __init__(self, recheck_s: float = 60.0) -> None:
        self.recheck_s = recheck_s
        self._cache: dict[Path, tuple[object, float, SessionSummary]] = {}
        """path -> (file stamp, when its recording state was asked (monotonic s), summary)"""
        self._lock = threading.Lock()

    def summary(self, path: Path) -> SessionSummary:
        """The session at ``path``: when it was made, its probes, whether it is being
        recorded now."""
        path = Path(path)
        database = path / DB_NAME
        stamp = (_stamp(database), _stamp(Path(f"{database}-wal")))
        now = time.monotonic()
        with self._lock:
            cached = self._cache.get(path)
        if cached is not None and cached[0] == stamp and now - cached[1] < self.recheck_s:
            return cached[2]
        recording = session_in_use(path)
        if cached is not None and cached[2].recording == recording:
            if cached[0] == stamp or recording:  # (a recording one's count is not shown)
                with self._lock:
                    self._cache[path] = (stamp, now, cached[2])
                return cached[2]
        summary = self._read(path, recording)
        with self._lock:
            self._cache[path] = (stamp, now, summary)
        return summary

    @staticmethod
    def _read(path: Path, recording: bool) -> SessionSummary:
        try:
            reader = SessionReader(path)
        except SessionError as error:
            return SessionSummary(path, None, None, recording, str(error))
        try:
            meta = reader.meta()
            created = meta.get("created_s")
            probes = sum(int(job["probes"]) for job in reader.jobs())
            created_s = float(created) if isinstance(created, int | float) else None
            return SessionSummary(path, created_s, probes, recording)
        except (SessionError, ValueError, TypeError, KeyError) as error:
            return SessionSummary(path, None, None, recording, str(error))
        finally:
            reader.close()

    def labels(self, paths: list[Path]) -> dict[str, Path]:
        """Unique, readable labels for ``paths``, newest first: each session's folder
        (relative to the folder they share, so nested ones are told apart), when it was
        made, and its probe count."""
        names = _short_names(paths)
        summaries = [self.summary(p) for p in paths]
        order = sorted(
            range(len(paths)),
            key=lambda i: -(summaries[i].created_s or _mtime(paths[i])),
        )
        out: dict[str, Path] = {}
        for i in order:
            label = summaries[i].label(names[i])
            n = 2
            while label in out:
                label = f"{summaries[i].label(names[i])} ({n})"
                n += 1
            out[label] = paths[i]
        return out


def _short_names(paths: list[Path]) -> list[str]:
    """Each session's folder name, with as many of its parent folders as it takes to
    tell it from the others (``tpu``; ``june/tpu`` and ``july/tpu``)."""
    parts = [Path(p).absolute().parts for p in paths]
    names: list[str] = []
    for i, mine in enumerate(parts):
        k = 1
        while k < len(mine) and any(
            j != i and theirs[-k:] == mine[-k:] for j, theirs in enumerate(parts)
        ):
            k += 1
        names.append("/".join(mine[-k:]))
    return names


def console_sessions(session_dir: Path) -> list[Path]:
    """The sessions a console recording into ``session_dir`` offers for review, newest
    first: those of its folder (``list_session_dirs``) and of the default sessions
    folder, where ``delineate scan`` and ``delineate serve`` record when not told
    otherwise (``default_sessions_dir``)."""
    from app.recording.session import default_sessions_dir

    found: dict[Path, Path] = {}
    for folder in (Path(session_dir).parent, default_sessions_dir()):
        for path in list_session_dirs(folder):
            found.setdefault(path.resolve(), path)
    return sorted(found.values(), key=_mtime, reverse=True)
