"""character-rl: learning drivers with characters in real SUMO traffic."""

__version__ = "0.1.0"
