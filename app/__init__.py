"""delineate: the application on top of ``hardware`` (the devices and their simulated
twins) and ``analysis`` (features, classifiers, plans, maps).

Its packages, lowest first; a module imports only from its own package or from a
package lower in this list (``tests/test_clock_and_layers.py`` checks it):

0. ``app.bench``: the bench's configuration, construction, calibration, single probes.
1. ``app.classifiers``: the classifier trained on a simulated scene, and its disk cache.
2. ``app.recording``: jobs, the event bus, sessions, scans, the live feed, exports.
3. ``app.experiments``: the paper's experiments: report, sensitivity, delineation
   scores, classifier training from sessions.
3. ``app.console.access``: observer keys, operator tokens, admission, the guard, the
   reverse proxy's configuration.
4. ``app.experiments.sweep``: plans scored over scenes, noise profiles and seeds (Ray).
5. ``app.console``: the browser console (viser) and the review of past sessions.
6. ``app.cli``: the ``delineate`` command, a table of the packages' commands.

Packages of one rank do not import each other. docs/ARCHITECTURE.md draws the whole.
"""

__version__ = "0.1.0"
