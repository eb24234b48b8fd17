"""Who may reach the console and what each may do: the observer key and operator token
(``keys``), the connection admission and the operator's role (``admission``, ``roles``),
the guard on every message (``guard``) and its link meter (``link_meter``), the page's
security headers (``page_headers``), and the nginx configuration of a remote console
(``proxy``).

May import ``app.bench``, ``app.classifiers`` and ``app.recording``; never the rest of
``app.console``."""
