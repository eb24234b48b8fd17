"""One browser's view of a scan, drawn from a ``ScanState`` into that client's own
scene and GUI: planned targets, probes coloured by the probability of the class the
viewer picked (with a colour bar), the probability map as a surface on the sample,
the boundary as a 3D line, the scan's status and progress, and a panel with the
force-displacement curve, both spectrograms, features and probabilities of the latest
or a clicked probe.

Everything here is display: a viewer's choices (colour class, selected probe) change
only what that viewer sees. Views are redrawn by ``ViewRefresher``'s thread, never by
the worker's, so a slow browser cannot hold up the bench.
"""

from __future__ import annotations

import html
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
import trimesh
import trimesh.visual
import viser
import viser.uplot as uplot

from app.console.page.status import (
    NOUNS,
    OBSERVER_ALARM_HELP,
    OBSERVER_HELP,
    OPERATOR_ALARM_HELP,
    OPERATOR_HELP,
    OPERATOR_LOST_HELP,
    REVIEW_HELP,
    bench_words,
    status_words,
)
from app.console.page.style import pinned_style_html, stale_banner_html
from app.recording.probability_colours import LUT, probability_rgb
from app.recording.scan_state import JobView, ProbabilityMap, ProbeMark, ScanState
from hardware.interfaces import AudioClip, ProbeTrace

log = logging.getLogger(__name__)
MM = 0.001
PLANNED_RGB = (230, 0, 230)
"""Planned targets: magenta, unlike every material's colour and the probability map's."""
BOUNDARY_RGB = (255, 225, 0)
"""The estimated boundary: yellow, which stands out on grey, green, black, red-brown and
white samples and on both ends of the probability colours."""
MARKER_RADIUS_MM = 1.0
PINNED_WIDTH_PX = 320
PINNED_LEFT_PX = 352
"""The status panel's gap from the canvas's left edge, px: right of the column viser's
notifications stack in (1 em from the left, 20 em wide at 16 px), so no number of them
covers E-STOP or Home."""
PINNED_TOP_PX = 56
"""The status panel's gap from the canvas's top, px: anchored at its top, it grows
downwards as its lines come and go, so E-STOP and Home (its first rows) never move; the
gap keeps them clear of the lost-link banner."""
STALE_REFRESH_S = 1.0
"""How often the lost-link banner's "stale since" time is renewed, s."""
LIFT_MM = 1.5
"""Probes, map and boundary are drawn this far above the probed surface, so the live
cloud's depth noise (about 1 mm at the camera's distance) does not hide them."""


def colour_bar_html(class_name: str) -> str:
    """A horizontal colour bar for P(``class_name``) from 0 to 1."""
    stops = ", ".join(
        f"rgb({r},{g},{b}) {i / 8 * 100:.0f}%" for i, (r, g, b) in enumerate(LUT[::32])
    )
    name = html.escape(class_name)
    return (
        f'<div style="font-size:0.8em">P({name})</div>'
        f'<div style="height:12px;border-radius:3px;background:linear-gradient(to right,{stops})">'
        "</div>"
        '<div style="display:flex;justify-content:space-between;font-size:0.75em">'
        "<span>0</span><span>0.5</span><span>1</span></div>"
    )


def map_mesh(pmap: ProbabilityMap, lift_mm: float = LIFT_MM) -> trimesh.Trimesh | None:
    """The probability map as a surface mesh (metres, vertex colours) over the probed
    area, ``lift_mm`` above the probed surface; ``None`` when it has no cells."""
    grid = pmap.grid
    h, w = grid.values.shape
    if h < 2 or w < 2:
        return None
    gx, gy = np.meshgrid(grid.x_mm, grid.y_mm)
    z = pmap.surface_z_mm + lift_mm
    vertices = np.column_stack([gx.ravel(), gy.ravel(), z.ravel()]) * MM
    finite = np.isfinite(grid.values)
    cell = finite[:-1, :-1] & finite[1:, :-1] & finite[:-1, 1:] & finite[1:, 1:]
    rows, cols = np.nonzero(cell)
    if rows.size == 0:
        return None
    a = rows * w + cols
    b, c, d = a + 1, a + w, a + w + 1
    faces = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    colours = np.column_stack(
        [probability_rgb(grid.values.ravel()), np.full(h * w, 255, dtype=np.uint8)]
    )
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=colours)
    mesh.remove_unreferenced_vertices()
    return mesh


def spectrogram_image(clip: AudioClip, height_px: int = 64) -> npt.NDArray[np.uint8]:
    """Both channels' spectrograms stacked (left on top), as an RGB image: 0 to 8 kHz
    from the bottom, log power, each channel scaled to its own range."""
    from scipy.signal import spectrogram

    rows = []
    for k in range(clip.samples.shape[1]):
        f, _t, sxx = spectrogram(
            clip.samples[:, k].astype(np.float64), fs=clip.rate_hz, nperseg=512, noverlap=384
        )
        band = sxx[f <= 8000.0]
        db = 10.0 * np.log10(band + 1e-12)
        lo, hi = np.percentile(db, 5), db.max()
        scaled = np.clip((db - lo) / max(hi - lo, 1e-6), 0.0, 1.0)[::-1]
        index = (scaled * 255).astype(int)
        picture = _viridis()[index]
        resized = _resize_rows(picture, height_px)
        rows.append(resized)
        rows.append(np.full((2, resized.shape[1], 3), 255, dtype=np.uint8))
    return np.concatenate(rows[:-1], axis=0)


def wav_bytes(clip: AudioClip) -> bytes:
    """The clip as a 16-bit PCM WAV file (left microphone on the left channel)."""
    import io

    from scipy.io import wavfile

    pcm = (np.clip(clip.samples, -1.0, 1.0) * 32767).astype(np.int16)
    buffer = io.BytesIO()
    wavfile.write(buffer, int(round(clip.rate_hz)), pcm)
    return buffer.getvalue()


LISTENING_PEAK_DBFS = -1.0
"""The player's clips are scaled (one gain for both channels) so their louder peak is at
this level: contact microphones record far below full scale (simulated probes peak near
-50 dBFS), which would play as silence."""


def listening_gain_db(clip: AudioClip, peak_dbfs: float = LISTENING_PEAK_DBFS) -> float:
    """The gain (dB, one for both channels, at most +60) that brings the clip's louder
    peak to ``peak_dbfs``; 0 for a silent clip."""
    peak = float(np.max(np.abs(clip.samples))) if clip.samples.size else 0.0
    if not np.isfinite(peak) or peak <= 0.0:
        return 0.0
    return float(min(60.0, peak_dbfs - 20.0 * np.log10(peak)))


def audio_html(clip: AudioClip) -> str:
    """An audio player for the clip: the two microphones as left and right, both scaled
    by one gain to a listening level (shown)."""
    import base64
    from dataclasses import replace

    gain_db = listening_gain_db(clip)
    loud = replace(clip, samples=(clip.samples * 10.0 ** (gain_db / 20.0)).astype(np.float32))
    data = base64.b64encode(wav_bytes(loud)).decode("ascii")
    return (
        '<div style="font-size:0.8em">listen: left and right microphones, '
        f"{gain_db:+.0f} dB for listening</div>"
        f'<audio controls preload="metadata" style="width:100%" '
        f'src="data:audio/wav;base64,{data}"></audio>'
    )


def _viridis() -> npt.NDArray[np.uint8]:
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    return (np.asarray(cmap(np.linspace(0.0, 1.0, 256)))[:, :3] * 255).round().astype(np.uint8)


def _resize_rows(image: npt.NDArray[np.uint8], height: int) -> npt.NDArray[np.uint8]:
    rows = np.linspace(0, image.shape[0] - 1, height).round().astype(int)
    width = min(image.shape[1], 320)
    cols = np.linspace(0, image.shape[1] - 1, width).round().astype(int)
    return image[rows][:, cols]


def _icosphere() -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32]]:
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=MARKER_RADIUS_MM * MM)
    return np.asarray(sphere.vertices, np.float32), np.asarray(sphere.faces, np.uint32)


ClipLoader = Callable[[ProbeMark], AudioClip | None]
TraceLoader = Callable[[ProbeMark], ProbeTrace | None]


class ClientView:
    """What one browser sees of the scan; ``refresh()`` redraws what changed."""

    def __init__(
        self,
        client: viser.ClientHandle,
        state: ScanState,
        *,
        load_clip: ClipLoader | None = None,
        load_trace: TraceLoader | None = None,
        order: float = 10.0,
        live_force: bool = True,
        colour_class: str | None = None,
    ) -> None:
        """``live_force``: show the live force of a bench (not in a review without one).
        ``colour_class``: the class to colour by at first (default: the state's
        boundary class, else its first)."""
        self.client = client
        self.state = state
        self._bench_state = state
        """Where the bench's latched state is read: the live scan's, also in review."""
        self.click_through: Callable[[tuple[float, float]], bool] | None = None
        """The operator's drawing: given a click's screen position (0..1 from the top
        left) on a probe, adds a vertex where it meets the surface and returns ``True``
        (the probe is not selected), or returns ``False`` when the operator is not
        drawing."""
        self._picked = False
        """The viewer chose the class to colour by (kept over a change of scan)."""
        self.load_clip = load_clip
        self.load_trace = load_trace
        self._lock = threading.Lock()
        self._dirty = {"jobs", "probes", "progress", "force"}
        self._class: str | None = _default_class(state, colour_class)
        self._selected: tuple[int, int] | None = None
        self._shown_probes = -1
        self._shown_map: tuple[Any, ...] | None = None
        self._shown_panel: tuple[Any, ...] | None = None
        self._marker = _icosphere()
        self._probe_keys: list[tuple[int, int]] = []
        self._probes_handle: Any = None
        self._handles: list[Any] = []
        gui = client.gui
        # Safety and state never scroll away: a small panel of its own, floating over
        # the top left of the 3D view, right of the notifications (the operator's E-STOP
        # joins it; see OperatorPanel).
        self.pinned_panel = gui.add_panel(order=-100)
        self.pinned = self.pinned_panel.add_tab("Bench status", viser.Icon.ACTIVITY)
        self._help = OBSERVER_HELP
        self._operator = False
        self._reviewing = False
        self._stale_at = -1.0
        with self.pinned:
            self._style = gui.add_html(pinned_style_html(), order=-1)
            self._stale = gui.add_html(stale_banner_html(time.time()), order=-0.5)
            self._bench = gui.add_markdown("", order=9, visible=False)
            self._status = gui.add_markdown("**Idle**: no job yet", order=10)
            self._progress = gui.add_progress_bar(0.0, animated=False, order=11, visible=False)
            self._queue = gui.add_markdown("", order=12)
            self._about = gui.add_markdown(OBSERVER_HELP, order=20)
        self.pinned_panel.float(x=PINNED_LEFT_PX, y=PINNED_TOP_PX, width=PINNED_WIDTH_PX)
        self.pinned_panel.expand()
        self._status_folder = gui.add_folder("Scan", order=order)
        with self._status_folder:
            classes = list(state.classes)
            self._class_dropdown = gui.add_dropdown(
                "Colour by",
                options=classes or ["(no classifier)"],
                initial_value=self._class if self._class in classes else None,
                visible=bool(classes),
            )
            self._colour_bar = gui.add_html(
                colour_bar_html(self._class or "class"), visible=bool(classes)
            )
            self._unclassified = gui.add_markdown(
                "probes are not classified: no classifier is loaded", visible=not classes
            )
            self._show_map = gui.add_checkbox("Probability map", initial_value=True)
            self._live_force_note = gui.add_markdown(
                "live force: shown while the tool descends", visible=live_force
            )
            self._live_force = gui.add_uplot(
                data=(np.zeros(1), np.zeros(1)),
                series=(
                    uplot.Series(label="time (s)"),
                    uplot.Series(label="force (N)", stroke="#2c7fb8", width=2),
                ),
                scales={"x": uplot.Scale(time=False, auto=True)},
                title="live force",
                aspect=2.0,
                visible=False,
            )
        self._probe_folder = gui.add_folder("Probe", order=order + 1)
        with self._probe_folder:
            self._probe_title = gui.add_markdown(
                "no probe yet: the latest probe shows here; click a probe in the scene to "
                "show that one"
            )
            self._curve = gui.add_uplot(
                data=(np.zeros(1), np.zeros(1)),
                series=(
                    uplot.Series(label="indentation (mm)"),
                    uplot.Series(label="force (N)", stroke="#c0392b", width=2),
                ),
                scales={"x": uplot.Scale(time=False, auto=True)},
                title="force vs indentation",
                aspect=1.6,
                visible=False,
            )
            self._spectrogram = gui.add_image(
                np.zeros((8, 8, 3), np.uint8),
                label="spectrograms (left, right; 0-8 kHz)",
                visible=False,
            )
            self._audio = gui.add_html("", visible=False)
            self._details = gui.add_markdown("")
            self._mfcc_folder = gui.add_folder(
                "MFCCs (advanced)", expand_by_default=False, visible=False
            )
            with self._mfcc_folder:
                self._mfcc = gui.add_markdown("")
        self._class_dropdown.on_update(self._class_changed)
        self._show_map.on_update(lambda _event: self._mark_dirty("probes"))

    def set_unclassified_note(self, text: str) -> None:
        """What the Scan panel says when the probes have no probabilities (Markdown)."""
        self._unclassified.content = text

    def set_help(self, text: str) -> None:
        """Replace the short explanation in the status panel (Markdown)."""
        self._help = text
        self._about.content = text

    def set_operator(self) -> None:
        """This browser is the operator's: its help says what to press."""
        self._operator = True
        self.set_help(OPERATOR_HELP)
        self._mark_dirty("jobs")

    def set_reviewing(self, reviewing: bool) -> None:
        """This browser shows a recorded session (``True``) or the live scan."""
        self._reviewing = reviewing
        self._mark_dirty("jobs")

    def keep_alive(self, now_s: float) -> None:
        """Renew the lost-link banner's time (wall clock, s), at most every
        ``STALE_REFRESH_S``: if the link drops, the banner the browser shows says since
        when its view is stale."""
        if now_s - self._stale_at < STALE_REFRESH_S:
            return
        self._stale_at = now_s
        self._stale.content = stale_banner_html(now_s)

    # -- viewer choices ------------------------------------------------------------------

    def _class_changed(self, _event: Any) -> None:
        value = str(self._class_dropdown.value)
        if value not in self.state.classes:  # a forged value: ignore it, show the truth
            return
        with self._lock:
            if value != self._class:
                self._picked = True
            self._class = value
        self._colour_bar.content = colour_bar_html(value)
        self._mark_dirty("probes")

    def set_state(
        self,
        state: ScanState,
        *,
        load_clip: ClipLoader | None = None,
        load_trace: TraceLoader | None = None,
    ) -> None:
        """Show another scan state (a replayed moment, or back to the live one)."""
        with self._lock:
            self.state = state
            if not (self._picked and self._class in state.classes):
                self._class = _default_class(state, None)
            self.load_clip, self.load_trace = load_clip, load_trace
            self._selected = None
            self._shown_map = None
            self._shown_panel = None
            self._probe_keys = [(-1, -1)]  # forces the markers to be re-sent
            self._dirty |= {"jobs", "probes", "progress", "force", "panel"}

    def colour_class(self) -> str | None:
        """The class this viewer colours by."""
        with self._lock:
            return self._class

    def probe_count(self) -> int:
        """How many probes this viewer's scene shows now."""
        with self._lock:
            return len(self._probe_keys)

    def select(self, key: tuple[int, int] | None) -> None:
        """Show probe ``key`` (job id, index) in the panel; ``None``: the latest."""
        with self._lock:
            self._selected = key
        self._mark_dirty("panel")

    def _mark_dirty(self, what: str) -> None:
        with self._lock:
            self._dirty.add(what)

    def changed(self, what: str) -> None:
        """The state changed (called from any thread; cheap)."""
        self._mark_dirty(what)

    # -- drawing -------------------------------------------------------------------------

    def refresh(self) -> None:
        """Redraw whatever changed since the last refresh (on the refresher's thread)."""
        with self._lock:
            dirty, self._dirty = self._dirty, set()
            class_name = self._class
        if not dirty:
            return
        classes = tuple(self.state.classes)
        if classes and classes != tuple(self._class_dropdown.options):
            self._class_dropdown.options = classes
        if classes and class_name not in classes:
            class_name = _default_class(self.state, None)
            with self._lock:
                self._class = class_name
        if class_name is not None and class_name in classes:
            if self._class_dropdown.value != class_name:
                self._class_dropdown.value = class_name
            bar = colour_bar_html(class_name)
            if self._colour_bar.content != bar:
                self._colour_bar.content = bar
        self._class_dropdown.visible = bool(classes)
        self._colour_bar.visible = bool(classes)
        self._unclassified.visible = not classes
        probes, jobs = self.state.snapshot()
        if dirty & {"jobs", "progress"}:
            self._draw_status(jobs)
        if dirty & {"jobs", "probes"}:
            self._draw_plan(jobs)
        if dirty & {"probes"}:
            self._draw_probes(probes, jobs, class_name)
            self._draw_map(class_name)
        if dirty & {"probes", "panel"}:
            self._draw_panel(probes)
        if "force" in dirty:
            self._draw_live_force()

    def _draw_status(self, jobs: dict[int, JobView]) -> None:
        bench = self._bench_state.bench
        line = bench_words(bench)
        self._bench.content = line
        self._bench.visible = bool(line)
        latched = bench is not None and (bool(bench.alarm) or not bench.connected)
        if self._operator and latched and bench is not None:
            help_text = OPERATOR_ALARM_HELP if bench.connected else OPERATOR_LOST_HELP
        elif latched:
            help_text = OBSERVER_ALARM_HELP
        elif self._reviewing:
            help_text = REVIEW_HELP
        else:
            help_text = self._help
        if self._about.content != help_text:
            self._about.content = help_text
        current = self.state.current_job()
        waiting = [v for v in jobs.values() if v.state == "queued" and v is not current]
        moment = "At this moment of the recording: " if self._reviewing else ""
        self._status.content = moment + status_words(current)
        total = current.total if current is not None else None
        running = current is not None and current.state in ("running", "paused")
        self._progress.visible = bool(total) and running
        if total and current is not None:
            self._progress.value = 100.0 * current.done / total
            self._progress.animated = current.state == "running"
        self._queue.content = (
            "next: " + ", ".join(f"job {v.id} ({NOUNS.get(v.kind, v.kind)})" for v in waiting)
            if waiting
            else ""
        )

    def _draw_plan(self, jobs: dict[int, JobView]) -> None:
        scene = self.client.scene
        current = self.state.current_job()
        if current is None or current.plan is None or current.kind != "scan":
            if current is None:
                scene.add_point_cloud(
                    "/stage/plan", points=np.zeros((0, 3), np.float32), colors=PLANNED_RGB
                )
            return
        targets = np.asarray(current.plan.targets, dtype=np.float64)
        if current.target_z_mm is not None and len(current.target_z_mm) == len(targets):
            z = current.target_z_mm
        else:
            z = np.full(len(targets), self.state.plan_height(current.id))
        points = np.column_stack([targets, z + LIFT_MM]) * MM
        scene.add_point_cloud(
            "/stage/plan",
            points=points.astype(np.float32),
            colors=PLANNED_RGB,
            point_size=1.0 * MM,
            point_shape="circle",
            precision="float32",
        )

    def _draw_probes(
        self, probes: list[ProbeMark], jobs: dict[int, JobView], class_name: str | None
    ) -> None:
        scene = self.client.scene
        if not probes:
            handle = getattr(self, "_probes_handle", None)
            if handle is not None:
                handle.remove()
                self._probes_handle = None
            self._probe_keys = []
            return
        positions = (
            np.array([(m.x_mm, m.y_mm, m.z_mm + LIFT_MM + MARKER_RADIUS_MM) for m in probes]) * MM
        ).astype(np.float32)
        values = np.array(
            [
                (m.probabilities or {}).get(class_name, np.nan) if class_name else np.nan
                for m in probes
            ]
        )
        colours = probability_rgb(values)
        keys = [m.key for m in probes]
        with self.client.atomic():
            if self._probes_handle is None or len(keys) != len(self._probe_keys):
                handle = scene.add_batched_meshes_simple(
                    "/stage/probes",
                    vertices=self._marker[0],
                    faces=self._marker[1],
                    batched_wxyzs=np.tile([1.0, 0.0, 0.0, 0.0], (len(keys), 1)),
                    batched_positions=positions,
                    batched_colors=colours,
                    lod="off",
                )
                self._probes_handle = handle

                @handle.on_click
                def _(event: Any) -> None:
                    through = self.click_through
                    if through is not None and through(tuple(event.screen_pos)):
                        return  # a vertex of the operator's drawing, through the probe
                    index = event.instance_index
                    if index is not None and 0 <= index < len(self._probe_keys):
                        self.select(self._probe_keys[index])

                self._probe_keys = keys
            else:
                self._probes_handle.batched_positions = positions
                self._probes_handle.batched_colors = colours
                self._probe_keys = keys

    def _draw_map(self, class_name: str | None) -> None:
        scene = self.client.scene
        pmap = self.state.probability_map(class_name) if class_name else None
        shown = (id(pmap), bool(self._show_map.value))
        if shown == self._shown_map:
            return
        self._shown_map = shown
        if pmap is None or not self._show_map.value:
            scene.add_line_segments("/stage/boundary", points=np.zeros((0, 2, 3)), colors=(0, 0, 0))
            scene.add_frame("/stage/map", show_axes=False)
            return
        mesh = map_mesh(pmap)
        if mesh is not None:
            scene.add_mesh_trimesh("/stage/map", mesh)
        segments = [
            np.stack([line[:-1], line[1:]], axis=1) for line in pmap.boundary_mm if len(line) > 1
        ]
        if segments:
            points = np.concatenate(segments) * MM + np.array([0.0, 0.0, (LIFT_MM + 0.3) * MM])
            scene.add_line_segments(
                "/stage/boundary",
                points=points.astype(np.float32),
                colors=BOUNDARY_RGB,
                thickness=4.0,
                thickness_units="screen",
            )
        else:
            scene.add_line_segments("/stage/boundary", points=np.zeros((0, 2, 3)), colors=(0, 0, 0))

    def _draw_live_force(self) -> None:
        live = self.state.live_force
        if live is None or live[1].size == 0:
            return
        _, t, f = live
        step = max(1, t.size // 1500)  # enough points for the plot's width
        self._live_force.data = (t[::step] - t[0], f[::step])
        if not self._live_force.visible:
            self._live_force.visible = True
            self._live_force_note.visible = False

    def _draw_panel(self, probes: list[ProbeMark]) -> None:
        with self._lock:
            selected = self._selected
        mark = None
        if selected is not None:
            mark = next((m for m in probes if m.key == selected), None)
        if mark is None and probes:
            mark = probes[-1]
        if mark is None:
            return
        shown = (mark.key, mark.predicted, tuple(sorted((mark.probabilities or {}).items())))
        if shown == self._shown_panel:
            return
        self._shown_panel = shown
        which = "clicked" if selected is not None and mark.key == selected else "latest"
        self._probe_title.content = (
            f"**{which} probe**: job {mark.job_id}, target {mark.index} at "
            f"({mark.x_mm:.2f}, {mark.y_mm:.2f}) mm, stopped by {mark.stop_reason}"
        )
        trace = mark.trace if mark.trace is not None else self._load(self.load_trace, mark)
        if trace is not None and trace.contact_index is not None:
            start, stop = trace.contact_index, max(trace.stop_index, trace.contact_index + 1)
            z0 = float(trace.tool_z_mm[start])
            depth = (z0 - trace.tool_z_mm[start : stop + 1]).astype(np.float64)
            force = trace.force_n[start : stop + 1].astype(np.float64)
            self._curve.data = (depth, force)
            self._curve.visible = True
        else:
            self._curve.visible = False
        clip = self._clip_of(mark)
        if clip is not None and clip.samples.shape[0] >= 1024:
            self._spectrogram.image = spectrogram_image(clip)
            self._audio.content = audio_html(clip)
        self._spectrogram.visible = self._audio.visible = (
            clip is not None and clip.samples.shape[0] >= 1024
        )
        self._details.content = _details_markdown(mark)
        mfcc = _mfcc_markdown(mark)
        self._mfcc.content = mfcc
        self._mfcc_folder.visible = bool(mfcc)

    def _clip_of(self, mark: ProbeMark) -> AudioClip | None:
        latest = self.state.latest_clip
        if latest is not None and latest[0] == mark.key:
            return latest[1]
        return self._load(self.load_clip, mark)

    @staticmethod
    def _load(loader: Callable[[ProbeMark], Any] | None, mark: ProbeMark) -> Any:
        if loader is None:
            return None
        try:
            return loader(mark)
        except Exception as error:  # a missing blob is shown, not raised
            log.warning("could not load the recording of probe %s: %s", mark.key, error)
            return None

    def close(self) -> None:
        """Remove this view's GUI (the client's scene goes with the client)."""
        for handle in (self._status_folder, self._probe_folder, self.pinned_panel):
            try:
                handle.remove()
            except Exception:
                pass


def _default_class(state: ScanState, wanted: str | None) -> str | None:
    """The class a new view colours by: ``wanted``, else the state's class of interest,
    else its first class (``None`` without classes)."""
    for name in (wanted, state.focus_class):
        if name and name in state.classes:
            return name
    return state.classes[0] if state.classes else None


def _details_markdown(mark: ProbeMark) -> str:
    lines = []
    if mark.probabilities:
        ranked = sorted(mark.probabilities.items(), key=lambda kv: -kv[1])
        lines.append("| class | probability |\n|---|---|")
        lines += [
            f"| {'**' + c + '**' if c == mark.predicted else c} | {p:.3f} |" for c, p in ranked
        ]
        lines.append("")
    elif mark.features:
        lines.append("not classified (no model loaded)\n")
    else:
        lines.append("no features: the probe made no usable contact\n")
    force = {k: v for k, v in mark.features.items() if not _is_mfcc(k)}
    if force:
        lines.append("| feature | value |\n|---|---|")
        lines += [f"| {k} | {v:.4g} |" for k, v in sorted(force.items())]
    return "\n".join(lines)


def _is_mfcc(name: str) -> bool:
    return "mfcc" in name


def _mfcc_markdown(mark: ProbeMark) -> str:
    """The MFCC means as one table, a column per microphone ("" without any)."""
    mfcc = {k: v for k, v in mark.features.items() if _is_mfcc(k)}
    if not mfcc:
        return ""
    channels = sorted({k.split("_mfcc_")[0].removeprefix("mic_") for k in mfcc})
    indices = sorted({k.split("_mfcc_")[-1] for k in mfcc})
    lines = ["| MFCC | " + " | ".join(channels) + " |", "|---" * (len(channels) + 1) + "|"]
    for i in indices:
        cells = [
            f"{mfcc[f'mic_{c}_mfcc_{i}']:.4g}" if f"mic_{c}_mfcc_{i}" in mfcc else ""
            for c in channels
        ]
        lines.append(f"| {i} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


class ViewRefresher:
    """Redraws every client's view a few times a second on its own thread."""

    def __init__(self, state: ScanState, period_s: float = 0.2) -> None:
        self.state = state
        self.period_s = period_s
        self._views: dict[int, ClientView] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._unsubscribe = state.subscribe(self._changed)
        self._thread = threading.Thread(target=self._run, name="console-views", daemon=True)
        self._thread.start()

    def add(self, client_id: int, view: ClientView) -> None:
        with self._lock:
            self._views[client_id] = view

    def remove(self, client_id: int) -> ClientView | None:
        with self._lock:
            return self._views.pop(client_id, None)

    def view(self, client_id: int) -> ClientView | None:
        with self._lock:
            return self._views.get(client_id)

    def _changed(self, what: str) -> None:
        with self._lock:
            views = list(self._views.values())
        for view in views:
            view.changed(what)

    def refresh_now(self) -> None:
        """Redraw every view now (the thread does this every ``period_s``)."""
        with self._lock:
            views = list(self._views.items())
        now = time.time()
        for client_id, view in views:
            try:
                view.keep_alive(now)
                view.refresh()
            except Exception:
                log.exception("redrawing the view of client %d failed", client_id)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.refresh_now()

    def stop(self) -> None:
        self._stop.set()
        self._unsubscribe()
        self._thread.join(timeout=2.0)
