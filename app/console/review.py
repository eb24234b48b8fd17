"""Reviewing past sessions in the console: a per-browser Sessions panel that opens a
session, scrubs it by probe or by time (with play and speed), shows the scene as it was
(probes, map, boundary, keyframe cloud, tool), and re-classifies it with another model
to compare maps side by side.

Each reviewer has their own timeline position, drawn into their own client scene by
the same ``ClientView`` that draws the live scan; review never touches the bench and
needs no token. Sessions and models are chosen from lists the server made, so a
browser cannot name a file.
"""

from __future__ import annotations

import html
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import numpy as np
import viser

from analysis.geometry import CloudProjector, voxel_decimate
from app.console.replay import Moment, SessionTimeline
from app.console.scan_state import ScanState
from app.console.views import ClientView
from app.session import SessionError

log = logging.getLogger(__name__)
MM = 0.001
SPEEDS = ("1x", "2x", "5x", "10x", "50x")


class Timelines:
    """Open timelines shared by every reviewer (one reader per session) and the clouds
    of their keyframes (a few kept)."""

    def __init__(self, max_clouds: int = 6) -> None:
        self._timelines: dict[Path, SessionTimeline] = {}
        self._clouds: OrderedDict[tuple[Path, int], tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._max_clouds = max_clouds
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
        self, timeline: SessionTimeline, keyframe_id: int, voxel_mm: float = 1.5
    ) -> tuple[np.ndarray, np.ndarray]:
        """A keyframe's stage-frame cloud: points (N, 3) mm and colours (N, 3) uint8."""
        key = (timeline.directory, keyframe_id)
        with self._lock:
            if key in self._clouds:
                self._clouds.move_to_end(key)
                return self._clouds[key]
        frame, transform = timeline.keyframe(keyframe_id)
        projector = CloudProjector(frame.intrinsics, transform)
        cloud = voxel_decimate(projector.points(frame.depth_mm, frame.color), voxel_mm)
        result = (np.asarray(cloud.points_mm, np.float32), np.asarray(cloud.colors, np.uint8))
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


class ReviewPanel:
    """One browser's Sessions panel."""

    def __init__(
        self,
        client: viser.ClientHandle,
        view: ClientView,
        timelines: Timelines,
        *,
        sessions: Callable[[], list[Path]],
        models: Callable[[], list[Path]] = list,
        live_state: ScanState | None = None,
        order: float = 30.0,
    ) -> None:
        self.client = client
        self.view = view
        self.timelines = timelines
        self.sessions = sessions
        self.models = models
        self.live_state = live_state
        self.timeline: SessionTimeline | None = None
        self.moment: Moment | None = None
        self._lock = threading.RLock()
        self._syncing = False
        self._playing = threading.Event()
        self._closed = threading.Event()
        self._choices: dict[str, Path] = {}
        self._model_choices: dict[str, Path] = {}
        gui = client.gui
        self.folder = gui.add_folder("Sessions", order=order)
        with self.folder:
            self.session_dropdown = gui.add_dropdown("Session", options=["(none)"])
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
        self.list_sessions()
        self.open_button.on_click(lambda _e: self._guarded(self._open_selected))
        self.live_button.on_click(lambda _e: self._guarded(self.back_to_live))
        self.probe_slider.on_update(lambda _e: self._guarded(self._probe_moved))
        self.time_slider.on_update(lambda _e: self._guarded(self._time_moved))
        self.play.on_update(lambda _e: self._guarded(self._play_changed))
        self.reclassify_button.on_click(lambda _e: self._guarded(self._reclassify))

    # -- choosing ------------------------------------------------------------------------

    def list_sessions(self) -> None:
        """Offer the sessions (and models) the server can see."""
        self._choices = {_label(p): p for p in self.sessions()}
        self.session_dropdown.options = list(self._choices) or ["(none)"]
        self._model_choices = {p.name: p for p in self.models()}
        self.model_dropdown.options = list(self._model_choices) or ["(none)"]

    def _guarded(self, action: Callable[[], None]) -> None:
        try:
            with self._lock:
                action()
        except SessionError as error:
            self.client.add_notification("Cannot open the session", str(error), color="red")
        except Exception as error:
            log.exception("review action failed")
            self.client.add_notification(
                "Review failed", f"{type(error).__name__}: {error}", color="red"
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
        self.timeline = timeline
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
        self.moment = moment
        self.view.set_state(moment.state, load_clip=timeline.clip, load_trace=timeline.trace)
        self._syncing = True
        try:
            self.probe_slider.value = moment.probes
        finally:
            self._syncing = False
        self._set_time_slider(moment.time_s)
        self._draw_scene(timeline, moment)
        meta = timeline.meta
        self.info.content = (
            f"**{html.escape(timeline.directory.name)}** ({meta.get('bench', '?')}"
            + (f", scene {meta['scene']}" if meta.get("scene") else "")
            + f"): {moment.probes} of {timeline.probe_count} probes, "
            f"{moment.time_s:.1f} of {timeline.duration_s:.1f} s"
        )
        return moment

    def _draw_scene(self, timeline: SessionTimeline, moment: Moment) -> None:
        scene = self.client.scene
        with self.client.atomic():
            # Hide the live cloud and tool in this browser while it reviews.
            scene.add_point_cloud(
                "/stage/cloud", points=np.zeros((0, 3), np.float32), colors=(0, 0, 0)
            )
            scene.add_frame("/stage/tool", show_axes=False)
            if moment.keyframe_id is not None:
                points, colours = self.timelines.cloud(timeline, moment.keyframe_id)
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
                    "/stage/review_cloud", points=np.zeros((0, 3), np.float32), colors=(0, 0, 0)
                )
            if moment.tool_xy_mm is not None:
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
        self.timeline, self.moment = None, None
        for name in ("/stage/cloud", "/stage/tool", "/stage/review_cloud", "/stage/review_tool"):
            self._remove_node(name)
        self.view.set_state(self.live_state, load_clip=self.view.load_clip, load_trace=None)
        self.probe_slider.disabled = self.time_slider.disabled = self.play.disabled = True
        self.info.content = "showing the live scan"

    def close(self) -> None:
        """Stop playing (the browser left)."""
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
        from analysis.models import load

        if self.timeline is None or self.moment is None:
            raise SessionError("open a session first")
        choice = str(self.model_dropdown.value)
        path = self._model_choices.get(choice)
        if path is None:
            raise SessionError(f"no model called {choice!r} here; pick one from the list")
        model = load(path)
        original = self.moment.state
        probes, jobs = original.snapshot()
        scored = ScanState(classes=tuple(model.classes))
        for job in jobs.values():
            scored.job_planned(job.id, job.kind, job.plan, z_mm=job.plan_z_mm)
        from dataclasses import replace

        usable = [m for m in probes if m.features]
        if not usable:
            raise SessionError("no probe of this session has features to classify")
        table = model.predict_proba([m.features for m in usable])
        for mark, row in zip(usable, table):
            p = {c: float(v) for c, v in zip(model.classes, row)}
            scored.add_probe(replace(mark, probabilities=p, predicted=max(p, key=p.__getitem__)))
        cls = self.view.colour_class() or model.classes[0]
        if cls not in model.classes:
            cls = model.classes[0]
        self.comparison.image = comparison_image(original, scored, cls, path.name)
        self.comparison.visible = True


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
                cmap="coolwarm",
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


def _label(path: Path) -> str:
    return path.name


def list_session_dirs(parent: Path) -> list[Path]:
    """Session directories directly inside ``parent`` (newest first)."""
    if not parent.is_dir():
        return []
    found = [p for p in parent.iterdir() if (p / "session.sqlite").is_file()]
    return sorted(found, key=lambda p: p.stat().st_mtime, reverse=True)


def review_models(directories: list[Path], extra: list[Path]) -> Callable[[], list[Path]]:
    """A function listing the ``.skops`` models in ``directories`` plus ``extra`` ones that
    ``analysis.models.load`` accepts. A file dropped into a shared sessions folder is
    untrusted: one that holds anything but a delineate model's types, or a malformed
    model, is left out (and logged once), never offered to a reviewer."""
    from analysis.models import is_loadable

    verdicts: dict[tuple[Path, float, int], str | None] = {}

    def acceptable(path: Path) -> bool:
        try:
            stat = path.stat()
        except OSError:
            return False
        key = (path, stat.st_mtime, stat.st_size)
        if key not in verdicts:
            verdicts[key] = is_loadable(path)
            if verdicts[key] is not None:
                log.warning("not offering the model %s: %s", path, verdicts[key])
        return verdicts[key] is None

    def models() -> list[Path]:
        found = list(extra)
        for directory in directories:
            if directory.is_dir():
                found += sorted(directory.glob("*.skops"))
        unique: dict[str, Path] = {}
        for path in found:
            if path.name not in unique and acceptable(path):
                unique[path.name] = path
        return list(unique.values())

    return models
