"""The classifier a simulated scene's console colours probes with: trained on the scene's
materials (``scene_model``), kept in a disk cache (``model_cache``), its progress shown
(``progress``).

May import ``app.bench``."""
