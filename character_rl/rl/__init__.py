"""Multi-character TD3: the learner, its collection, training, and the frozen :class:`Policy` users load."""

from character_rl.rl.policy import Policy

__all__ = ["Policy"]
