"""What viser's page cannot be told from Python, done with a style sheet that the status
panel carries in an HTML element (the third place delineate reaches into viser's
internals, beside the page headers and the door; the names are viser 1.1's page, and
the Chromium tests check them):

- **the status panel cannot be folded away**: viser minimizes a floating panel on a tap
  of its grip bar, its header or its minimize button, and the panel holds E-STOP and
  Home; those take no clicks here (the panel cannot be dragged either: it is placed
  clear of the notifications);
- **the lost-link banner**: while its socket is closed, viser dims every panel to
  ``opacity: 0.5`` and blocks its clicks (its ``DisconnectedGate``); while the status
  panel is dimmed so, the page shows a banner across its top (the page's own
  ``::after``, so it is neither dimmed nor under a panel) with the last time the console
  renewed it: since when the view is stale.
"""

from __future__ import annotations

import time

PINNED_MARK = "data-delineate-pinned"
"""The attribute that marks the status panel's floating window (by what it contains)."""

_PANEL = f"[data-floating-window]:has([{PINNED_MARK}])"
STYLE = f"""
{_PANEL} [data-dock-griphandle], {_PANEL} [data-dock-header], {_PANEL} [data-dock-strip] {{
  pointer-events: none;
}}
{_PANEL} [data-dock-minimize] {{ display: none !important; }}
"""


def pinned_style_html() -> str:
    """The status panel's mark and the page's style sheet (one HTML element)."""
    return f"<span {PINNED_MARK} hidden></span><style>{STYLE}</style>"


def stale_banner_html(now_s: float) -> str:
    """The lost-link banner as renewed at ``now_s`` (wall clock, s): a style sheet that
    shows nothing while the link lives."""
    since = time.strftime("%H:%M:%S", time.localtime(now_s))
    text = (
        f"No link to the console since {since}: this view is stale and its buttons do "
        "nothing. If the bench must stop, use its hardware E-stop."
    )
    return (
        f'<style>body:has(div[style*="opacity: 0.5"] [{PINNED_MARK}])::after {{'
        f' content: "{text}"; position: fixed; top: 0; left: 0; right: 0;'
        " z-index: 100000; padding: 0.7em 1em; background: #b00020; color: #fff;"
        " font: 600 1.15em/1.4 sans-serif; text-align: center; pointer-events: none; }"
        "</style>"
    )
