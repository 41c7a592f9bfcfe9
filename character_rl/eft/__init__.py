"""Episodic future thinking (paper section 4, SPEC §10): agents that infer their neighbours' characters online,
foresee their moves with the kinematic model D, and act on the predicted observation; the paper's protocol.

``config`` (modes, horizon, the online inference's budget), ``foresight`` (D on the ring and the prediction, pure
math), ``network_world`` (D on a roundabout's lane graph), ``online`` (the sliding windows and warm-started
estimates), ``agent`` (the agents on a :class:`~character_rl.env.core.RingTraffic` or a
:class:`~character_rl.env.network.NetworkTraffic`), ``protocol`` and ``report`` (Table 2). The whole mechanism:
``docs/eft.md``.
"""
