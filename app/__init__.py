"""delineate: the application (CLI, config, console) on top of ``hardware`` and ``analysis``."""

__version__ = "0.1.0"
