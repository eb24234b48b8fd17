"""The status panel's words: what the bench has latched, the current job in plain words,
and the short help under them for each kind of viewer and state."""

from __future__ import annotations

import html

from app.recording.bus import BenchStateChanged
from app.recording.scan_state import JobView

OBSERVER_HELP = (
    "You are watching the bench live. Probes are coloured by the classifier's "
    "probability (bar under **Scan**); click one for its force curve and sound. "
    "**Sessions** replays past scans."
)
OPERATOR_HELP = (
    "Draw an ROI on the sample (**Draw**), check the plan's magenta targets, then "
    "**Run**. **E-STOP** (or Esc, when no field has the cursor) stops the bench at once."
)
OPERATOR_ALARM_HELP = (
    "The bench is in alarm and will not move. Check the sample and the tool, then press "
    "**Home** to clear the alarm and re-home. **E-STOP** stops it at once."
)
OPERATOR_LOST_HELP = (
    "The bench does not answer. Use the **hardware E-stop** on the bench if anything "
    "moves; check its USB cable and power, then restart the console (what was recorded "
    "is kept, and **Resume** continues the scan)."
)
REVIEW_HELP = (
    "You are reviewing a recorded session as it was at the moment the sliders under "
    "**Sessions** pick; nothing here moves the bench. Click a probe for its force curve "
    "and sound."
)
OBSERVER_ALARM_HELP = (
    "The bench is in alarm; it moves again once the operator presses Home. Probes are "
    "coloured by the classifier's probability (bar under **Scan**)."
)

NOUNS = {"scan": "scan", "home": "homing", "calibrate": "calibration"}
STATE_WORDS = {
    "queued": "waiting to start",
    "running": "running",
    "paused": "paused",
    "completed": "finished",
    "cancelled": "cancelled",
    "failed": "stopped",
    "interrupted": "interrupted (the console stopped)",
}


def duration_words(seconds: float) -> str:
    """``seconds`` as a person says it: "40 s", "3 min 20 s", "1 h 5 min"."""
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes, secs = divmod(int(round(seconds)), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s" if minutes < 10 else f"{minutes} min"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes} min"


def bench_words(bench: BenchStateChanged | None) -> str:
    """What the bench has latched, in one Markdown line (empty: nothing to say)."""
    if bench is None:
        return ""
    if not bench.connected:
        return (
            "**Bench not answering**: nothing it does is shown. Use its hardware E-stop if "
            "it moves; check the USB cable and power, then restart the console."
        )
    if bench.alarm:
        return f"**Alarm latched: {html.escape(bench.alarm)}**. Press **Home** to clear it."
    return ""


def status_words(current: JobView | None) -> str:
    """The one-line status (Markdown) of the current job in plain words: what, its
    state, probes done of the total and the time left; a stopped job's reason."""
    if current is None:
        return "**Idle**: no job yet"
    noun = NOUNS.get(current.kind, current.kind)
    state = STATE_WORDS.get(current.state, current.state)
    if current.state == "failed":
        head = f"**Alarm**: job {current.id} ({noun}) stopped"
    else:
        head = f"**{noun.capitalize()}** (job {current.id}): {state}"
    parts = [head]
    total = current.total or 0
    if current.kind == "scan" and total:
        parts.append(f"{current.done} of {total} probes done")
        if current.state == "running" and current.eta_s:
            parts.append(f"about {duration_words(current.eta_s)} left")
    line = " · ".join(parts)
    message = current.message
    if message and not message.startswith(("from target", "resume from")):
        line += f"\n\n{html.escape(message)}"
    return line
