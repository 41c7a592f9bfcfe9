"""The Policy file format: round trip, atomic save, clear errors for anything that is not a policy file."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

import character_rl.rl.policy as policy_module
from character_rl.env.layout import CharacterSpace
from character_rl.rl import Policy
from character_rl.rl.networks import Actor
from character_rl.rl.policy import FORMAT_VERSION
from character_rl.rl.td3 import TD3, TD3Config

SPACE = CharacterSpace(low=(0.5, 0.0, 0.0), high=(1.5, 1.0, 2.0))
OBS = np.random.default_rng(0).uniform(-1, 1, (5, 18)).astype(np.float32)


def trained_policy(metadata: dict | None = None) -> Policy:
    td3 = TD3(TD3Config(hidden=(8, 8)), SPACE, seed=3)
    return Policy.from_td3(td3, metadata or {"seed": 3, "v_max_mps": 10.0})


def test_save_load_round_trip_keeps_actions_space_and_metadata(tmp_path) -> None:
    policy = trained_policy()
    policy.save(tmp_path / "policy.pt")
    loaded = Policy.load(tmp_path / "policy.pt")
    np.testing.assert_array_equal(loaded.act(OBS), policy.act(OBS))
    assert loaded.character_space == SPACE
    assert loaded.metadata == policy.metadata
    assert loaded.metadata["v_max_mps"] == 10.0 and loaded.metadata["td3_config"]["hidden"] == [8, 8]


def test_act_is_deterministic_and_takes_one_row_or_a_batch() -> None:
    policy = trained_policy()
    actions = policy.act(OBS)
    assert actions.shape == (5, 2) and actions.dtype == np.float32 and np.abs(actions).max() <= 1.0
    np.testing.assert_array_equal(policy.act(OBS), actions)
    np.testing.assert_array_equal(policy.act(OBS[2]), actions[2])
    with pytest.raises(ValueError, match="obs"):
        policy.act(np.zeros((5, 17)))


def test_act_gives_the_actors_own_numbers_to_the_bit_and_follows_new_weights() -> None:
    policy = Policy.default()
    rng = np.random.default_rng(1)
    for rows in (1, 12, 21, 700):
        x = rng.uniform(-1, 1, (rows, 18)).astype(np.float32)
        with torch.no_grad():
            np.testing.assert_array_equal(policy.act(x), policy.actor(torch.from_numpy(x)).numpy())
    other = trained_policy()
    policy = trained_policy()
    policy.actor.load_state_dict(Actor((8, 8), generator=torch.Generator().manual_seed(9)).state_dict())  # in place
    assert not np.array_equal(policy.act(OBS), other.act(OBS))
    np.testing.assert_array_equal(policy.act(OBS), policy.actor(torch.from_numpy(OBS)).numpy())
    policy.actor.mlp.flat = torch.nn.Parameter(other.actor.mlp.flat.detach().clone())  # replaced
    np.testing.assert_array_equal(policy.act(OBS), other.act(OBS))
    twin = copy.deepcopy(other)  # its views are copies too: they must not stand for the copy's own weights
    twin.actor.load_state_dict(Actor((8, 8), generator=torch.Generator().manual_seed(9)).state_dict())
    np.testing.assert_array_equal(twin.act(OBS), twin.actor(torch.from_numpy(OBS)).numpy())
    other.actor.mlp.flat.data = twin.actor.mlp.flat.detach().clone()  # new memory under the same Parameter
    np.testing.assert_array_equal(other.act(OBS), twin.act(OBS))


def test_actor_is_frozen_but_differentiable_with_respect_to_the_character() -> None:
    policy = trained_policy()
    x = torch.as_tensor(OBS).requires_grad_(True)
    policy.actor(x).sum().backward()
    assert x.grad is not None and x.grad[:, 14:17].abs().sum() > 0
    assert all(not p.requires_grad for p in policy.actor.parameters())


def test_from_td3_records_provenance_and_copies_the_weights() -> None:
    td3 = TD3(TD3Config(hidden=(8, 8)), SPACE, seed=3)
    policy = Policy.from_td3(td3, {"n_updates": -1, "seed": 3})
    assert policy.metadata["seed"] == 3 and policy.metadata["n_updates"] == -1  # the caller's keys win
    assert set(policy.metadata["versions"]) == {"character_rl", "torch", "numpy"}
    before = policy.act(OBS)
    with torch.no_grad():
        td3.actor.mlp.flat.add_(1.0)
    np.testing.assert_array_equal(policy.act(OBS), before)


def test_save_is_atomic_and_leaves_no_temporary_file(tmp_path, monkeypatch) -> None:
    path = tmp_path / "policy.pt"
    old = trained_policy({"run": "old"})
    old.save(path)

    def failing_save(obj: object, f: object) -> None:
        f.write(b"half a file")  # type: ignore[attr-defined]
        raise OSError("disk full")

    monkeypatch.setattr(policy_module.torch, "save", failing_save)
    with pytest.raises(OSError, match="disk full"):
        trained_policy({"run": "new"}).save(path)
    monkeypatch.undo()
    assert Policy.load(path).metadata["run"] == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["policy.pt"]


def test_load_rejects_a_file_that_is_not_a_policy(tmp_path) -> None:
    garbage = tmp_path / "notes.pt"
    garbage.write_text("not a torch file")
    with pytest.raises(ValueError, match="not a character-rl policy file"):
        Policy.load(garbage)
    checkpoint = tmp_path / "td3.pt"
    torch.save(TD3(TD3Config(hidden=(8, 8)), SPACE).state_dict(), checkpoint)
    with pytest.raises(ValueError, match="not a character-rl policy file"):
        Policy.load(checkpoint)
    training = tmp_path / "checkpoint.pt"
    torch.save({"buffer": {"rows": np.zeros((3, 4), np.float32)}}, training)  # numpy arrays: pickled objects
    with pytest.raises(ValueError, match=r"as a training checkpoint does; a run's policy is the policy.pt beside"):
        Policy.load(training)


@pytest.mark.parametrize("content", [b"not a policy", bytes(np.random.default_rng(0).integers(0, 256, 4000,
                                                                                        dtype=np.uint8)),
                                     b"vehicle_id,c1,c2,c3\nagent_0,1,1,1\n"])
def test_a_file_that_is_not_a_policy_is_one_line_naming_it(tmp_path, content: bytes) -> None:
    path = tmp_path / "junk.pt"
    path.write_bytes(content)
    with pytest.raises(ValueError) as info:
        Policy.load(path)
    message = str(info.value)
    assert message.startswith(f"policy: {path} is not a character-rl policy file (torch cannot read it: ")
    assert "\n" not in message and "weights_only" not in message  # not torch's advice to unpickle code


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_policy_with_non_finite_weights_is_refused_at_load(tmp_path, bad: float) -> None:
    policy = trained_policy()
    policy.actor.mlp.flat.data[[3, 7]] = bad
    path = tmp_path / "policy.pt"
    policy.save(path)
    with pytest.raises(ValueError, match=r"^policy: .*policy\.pt: the actor's weights hold 2 NaN or infinite value"):
        Policy.load(path)


def test_load_rejects_another_format_version(tmp_path) -> None:
    path = tmp_path / "policy.pt"
    trained_policy().save(path)
    state = torch.load(path, weights_only=True)
    state["format_version"] = FORMAT_VERSION + 1
    torch.save(state, path)
    with pytest.raises(ValueError, match="format version"):
        Policy.load(path)


def test_load_rejects_a_damaged_policy_file(tmp_path) -> None:
    path = tmp_path / "policy.pt"
    trained_policy().save(path)
    state = torch.load(path, weights_only=True)
    state["hidden"] = [16, 16]  # weights no longer fit
    torch.save(state, path)
    with pytest.raises(ValueError, match="damaged") as info:
        Policy.load(path)
    assert "\n" not in str(info.value)


def test_load_of_a_missing_file_names_it(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"missing\.pt"):
        Policy.load(tmp_path / "missing.pt")


def test_a_folder_given_as_the_policy_names_the_policy_file_in_it(tmp_path) -> None:
    run = tmp_path / "runs" / "x"
    run.mkdir(parents=True)
    with pytest.raises(ValueError, match=r"^policy: .*x is a folder with no policy\.pt in it; give a policy file"):
        Policy.load(run)
    (run / "checkpoint.pt").write_bytes(b"")  # a training run that has not ended
    with pytest.raises(ValueError) as info:
        Policy.load(run)
    assert str(info.value) == (f"policy: {run} is a folder, a training run without its policy.pt yet (checkpoint.pt "
                               f"is no policy file): `character-rl train --resume --out {run}` finishes it")
    trained_policy().save(run / "policy.pt")
    with pytest.raises(ValueError) as info:
        Policy.load(run)
    assert str(info.value) == f"policy: {run} is a folder; its policy is {run / 'policy.pt'}"


def test_the_cli_names_a_folder_given_as_the_policy_in_one_line(tmp_path, capsys) -> None:
    from character_rl.cli import main

    run = tmp_path / "run"
    run.mkdir()
    trained_policy().save(run / "policy.pt")
    assert main(["rollout", "--policy", str(run), "--out", str(tmp_path / "t.parquet")]) == 2
    assert capsys.readouterr().err == f"error: policy: {run} is a folder; its policy is {run / 'policy.pt'}\n"
    assert not (tmp_path / "t.parquet").exists()


def test_metadata_must_be_plain_data() -> None:
    with pytest.raises(ValueError, match="metadata"):
        Policy(Actor((8, 8)), SPACE, {"config": object()})


def test_default_without_a_shipped_policy_says_how_to_train_one(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(policy_module, "DEFAULT_POLICIES", {"ring": tmp_path / "policy.pt",
                                                            "roundabout": tmp_path / "roundabout" / "policy.pt"})
    with pytest.raises(FileNotFoundError, match="character-rl train --preset quick --out runs/quick"):
        Policy.default()
    with pytest.raises(FileNotFoundError, match=r"--config runners/configs/roundabout\.toml --out runs/roundabout"):
        Policy.default("roundabout")
    with pytest.raises(ValueError, match="world: the shipped policies are ring, roundabout's; got 'highway'"):
        Policy.default("highway")


def test_the_shipped_default_loads_through_the_public_import() -> None:
    import character_rl.rl

    policy = character_rl.rl.Policy.default()
    actions = policy.act(OBS)
    assert actions.shape == (5, 2) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1.0)
    assert policy.character_space.low == (0.0, 0.0, 0.0) and policy.character_space.high == (2.0, 2.0, 2.0)


def test_the_shipped_policy_carries_its_provenance_file() -> None:
    """policy.pt's metadata and assets/provenance.json are one record, with the command that reproduces it."""
    import json

    from character_rl.paths import DEFAULT_POLICY

    metadata = Policy.default().metadata
    record = json.loads((DEFAULT_POLICY.parent / "provenance.json").read_text())
    # beside the metadata, what runners/shipped_provenance.py adds: the file's facts and what is not recorded
    assert {k: v for k, v in record.items() if k not in ("policy_file", "not_recorded")} == metadata
    assert metadata["command"].startswith("character-rl train --preset quick")
    assert {"config", "seed", "versions", "git_commit", "wall_s", "final_metrics", "reproduce",
            "cpu_capability"} <= set(metadata)
    assert metadata["reproduce"].startswith(f"git checkout {metadata['git_commit']} && make install && .venv/bin/"
                                            f"{metadata['command']}")
