"""Sweeps: plans scored on simulated scenes × noise profiles × seeds, one Ray task each
(``run``), from a TOML spec (``spec``), into a table (``table``) and its summary
(``summary``).

May import ``app.experiments`` and what it may import."""
