"""The recording path: probe jobs run by the hardware worker (``jobs``), the event bus
they publish on (``bus``), the session store on disk (``session``), headless scans
(``scan``), the camera's live feed (``live``), the state a scan's events build
(``scan_state``) and its replay (``replay``), the probability colours, and exports
(``export``).

May import ``app.bench`` and ``app.classifiers``."""
