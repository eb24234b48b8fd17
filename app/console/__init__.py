"""The browser console (viser): the operator's scene, panels and drawing tools, the
observers' view, the review of past sessions, the point-cloud stream. It never touches a
device: it sends jobs to the hardware worker of ``app.recording.jobs`` and draws what the
event bus says. Who may connect and do what is in ``app.console.access``.

May import ``app.bench``, ``app.classifiers``, ``app.recording`` and
``app.console.access``; never ``app.experiments``."""
