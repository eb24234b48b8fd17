"""The paper's experiments on the simulated bench: the report and its findings
(``report``, ``report_findings``), the material rasters and the sensitivity of the
features to the noise (``material_rasters``, ``sensitivity``), how well a plan finds a
boundary (``delineation``), and classifiers trained from recorded sessions
(``training``). Sweeps of plans over scenes are in ``app.experiments.sweep``.

May import ``app.bench``, ``app.classifiers`` and ``app.recording``."""
