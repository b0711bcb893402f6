"""dlirl: drive like the locals."""

__version__ = "0.1.0"
