"""The frozen, deterministic multi-character actor that users load: :class:`Policy` and its file format.

A policy file is a ``torch.save``-d dict of tensors and plain data, read back with
``torch.load(weights_only=True)`` (no code is unpickled)::

    format          "character-rl-policy"
    format_version  1
    hidden          hidden layer widths of the actor, e.g. [64, 64]
    inputs          numbers in its policy input: 18, or 20 with route inputs (absent: 18)
    actor           the Actor's state dict (one flat float32 tensor)
    character_space {"low": [c1, c2, c3], "high": [c1, c2, c3]}
    metadata        JSON-like provenance: TD3 config, seed, versions, v_max, ...
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shlex
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from character_rl import __version__
from character_rl.atomic import atomic_output
from character_rl.env.layout import POLICY_INPUT_DIM, CharacterSpace
from character_rl.paths import DEFAULT_POLICIES
from character_rl.rl.networks import Actor, StackedMLP, as_policy_input
from character_rl.rl.td3 import character_space_from_state, character_space_state

if TYPE_CHECKING:
    from character_rl.rl.td3 import TD3

FORMAT_NAME = "character-rl-policy"
FORMAT_VERSION = 1
TRAIN_HINTS = {"ring": "character-rl train --preset quick --out runs/quick",
               "roundabout": "character-rl train --preset quick --config runners/configs/roundabout.toml --out "
                             "runs/roundabout"}
"""How to train each world's shipped policy again (from the checkout's root)."""
RUN_POLICY = "policy.pt"  # the policy file in a training run's folder
RUN_CHECKPOINT = "checkpoint.pt"  # and its checkpoint, until the run ends
ActFn = Callable[[np.ndarray], np.ndarray]  # a policy's act: inputs [n, 18] -> proto-actions [n, 2]


def save_atomic(obj: object, path: str | os.PathLike[str]) -> None:
    """``torch.save(obj, path)`` atomically (:func:`~character_rl.atomic.atomic_output`), creating the folder."""
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        torch.save(obj, f)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads; restore the previous count afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _plain_metadata(metadata: dict[str, Any]) -> dict[str, Any]:
    """``metadata`` as plain JSON data (tuples become lists), so that the file needs no pickled classes."""
    try:
        return json.loads(json.dumps(metadata))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"metadata: must be plain JSON-like data (str, numbers, bools, lists, dicts): {exc}") from exc


class Policy:
    """A trained actor, frozen: policy input [B, 18] -> deterministic proto-actions [B, 2] in [-1, 1].

    ``actor`` is the torch module itself (parameters frozen, autograd still flows to its input, e.g. to
    the character c); ``character_space`` is the C the actor was trained on (its input sees c scaled to
    [-1, 1] over that box); ``metadata`` holds the provenance.
    """

    def __init__(self, actor: Actor, character_space: CharacterSpace, metadata: dict[str, Any] | None = None) -> None:
        self.actor = actor.eval().requires_grad_(False)
        self.character_space = character_space
        self.metadata = _plain_metadata(metadata or {})
        # made once, and again whenever the parameters' memory is no longer the one they view (a copied policy,
        # replaced parameters): a rollout's act on a row per agent is faster without per-call view ops
        self._operands, self._operands_of = self.actor.mlp.operands(), self.actor.mlp.flat.data_ptr()

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Proto-actions (acceleration, lane) for policy inputs ``obs`` [B, 18] -> [B, 2] (or [18] -> [2]); the
        same numbers as ``actor(obs)``, to the bit."""
        x, single = as_policy_input(obs, self.actor.input_dim)
        if self._operands_of != self.actor.mlp.flat.data_ptr():
            self._operands, self._operands_of = self.actor.mlp.operands(), self.actor.mlp.flat.data_ptr()
        out = torch.tanh(StackedMLP.evaluate(self._operands, x)[0]).numpy()
        return out[0] if single else out

    @property
    def route_inputs(self) -> bool:
        """Whether the actor takes the two route inputs (a 20-number policy input, env/route.py)."""
        return self.actor.input_dim > POLICY_INPUT_DIM

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the policy file atomically (see the module docstring for its contents)."""
        save_atomic(
            {
                "format": FORMAT_NAME,
                "format_version": FORMAT_VERSION,
                "hidden": list(self.actor.hidden),
                "inputs": self.actor.input_dim,
                "actor": self.actor.state_dict(),
                "character_space": character_space_state(self.character_space),
                "metadata": self.metadata,
            },
            path,
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Policy:
        """Read a policy file written by :meth:`save`; a clear ValueError for anything else."""
        path = Path(path)
        if path.is_dir():
            raise ValueError(_folder_given(path))
        if not path.is_file():
            raise FileNotFoundError(f"policy file not found: {path}")
        state = _read_policy_file(path)
        try:
            actor = Actor(tuple(state["hidden"]), input_dim=int(state.get("inputs", POLICY_INPUT_DIM)))
            actor.load_state_dict(state["actor"])
            space = character_space_from_state(state["character_space"])
        except (KeyError, TypeError, RuntimeError, ValueError) as exc:
            reason = " ".join(str(exc).split())  # load_state_dict's report spans lines
            raise ValueError(f"policy: {path}: a damaged character-rl policy file ({type(exc).__name__}: {reason})"
                             ) from exc
        if n_bad := sum(int((~torch.isfinite(p)).sum()) for p in actor.parameters()):
            raise ValueError(f"policy: {path}: the actor's weights hold {n_bad} NaN or infinite value(s); it cannot "
                             "drive or explain anyone (a diverged training run?): train it again or use another")
        return cls(actor, space, state.get("metadata", {}))

    @classmethod
    def from_td3(cls, td3: TD3, metadata: dict[str, Any] | None = None) -> Policy:
        """A frozen copy of a learner's actor. ``metadata`` is added to the provenance recorded here (TD3 config,
        number of updates, package versions); its keys win, except ``versions``, which is merged into the package
        versions."""
        actor = Actor(td3.config.hidden, input_dim=td3.actor.input_dim)
        actor.load_state_dict(td3.actor.state_dict())
        provenance = {
            "td3_config": dataclasses.asdict(td3.config),
            "n_updates": td3.n_updates,
            "versions": {"character_rl": __version__, "torch": torch.__version__, "numpy": np.__version__},
        }
        extra = dict(metadata or {})
        provenance["versions"].update(extra.pop("versions", {}))  # type: ignore[attr-defined]
        return cls(actor, td3.character_space, {**provenance, **extra})

    @classmethod
    def default(cls, world: str = "ring") -> Policy:
        """The pretrained policy shipped with the package for ``world``: the ring's (``character_rl/assets/
        policy.pt``) or the roundabout's (``character_rl/assets/roundabout/policy.pt``)."""
        if (path := DEFAULT_POLICIES.get(world)) is None:
            raise ValueError(f"world: the shipped policies are {', '.join(DEFAULT_POLICIES)}'s; got {world!r}")
        if not path.is_file():
            raise FileNotFoundError(
                f"no pretrained policy is shipped at {path}; train one with `{TRAIN_HINTS[world]}` "
                "and load the policy file it writes with Policy.load(path)"
            )
        return cls.load(path)


def _read_policy_file(path: Path) -> dict[str, Any]:
    """The dict in a policy file, after checking its format tag and version."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for files that are not its own
        raise ValueError(f"policy: {path} is not a character-rl policy file (torch cannot read it: "
                         f"{_load_failure(exc)})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT_NAME:
        raise ValueError(f"policy: {path} is not a character-rl policy file: no '{FORMAT_NAME}' format tag")
    if state.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"policy: {path}: format version {state.get('format_version')!r}; this character-rl "
            f"({__version__}) reads version {FORMAT_VERSION}"
        )
    return state


def _folder_given(folder: Path) -> str:
    """The error for a folder given as the policy file: the policy file in it, or what the folder lacks."""
    if (folder / RUN_POLICY).is_file():
        return f"policy: {folder} is a folder; its policy is {folder / RUN_POLICY}"
    if (folder / RUN_CHECKPOINT).is_file():
        resume = shlex.join(["character-rl", "train", "--resume", "--out", str(folder)])
        return (f"policy: {folder} is a folder, a training run without its {RUN_POLICY} yet ({RUN_CHECKPOINT} is no "
                f"policy file): `{resume}` finishes it")
    return f"policy: {folder} is a folder with no {RUN_POLICY} in it; give a policy file, e.g. a run's {RUN_POLICY}"


def _load_failure(exc: Exception) -> str:
    """torch.load's complaint in one line: the unpickler's own reason, without torch's advice on ``weights_only``
    (which would have the user unpickle code from a file that is not a policy)."""
    text = str(exc)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1].split("Check the documentation", 1)[0]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if lines and lines[0].startswith("Unsupported global"):  # pickled objects, which a policy file never holds
        return ("it holds pickled Python objects, as a training checkpoint does; a run's policy is the policy.pt "
                "beside its checkpoint.pt")
    return lines[0] if lines else type(exc).__name__
