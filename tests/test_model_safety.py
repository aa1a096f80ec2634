"""Reading and writing model folders safely (issue 22, items 2, 6 and 7).

* ``training.models export --overwrite`` deletes only a folder that holds an exported trigger, and names must be
  plain folder names inside ``models/`` (a scratch tree with a bystander file checks that nothing else goes);
* model folders that cannot be read right are refused with an error naming the file (statistics or calibration
  missing, a bad ``logit_offset``, a ``config.json`` that does not describe the network), a truncated newest
  checkpoint falls back to the older one, an N far beyond the training N warns, sizes that cannot fit in memory
  are refused before anything is allocated;
* ``models/SHA256SUMS`` lists every shipped file with its sum, a tampered or unlisted file of ``models/`` is
  refused before it is read, a folder elsewhere warns once; statistics are JSON, and folders of earlier versions
  with only ``vecnormalize.pkl`` still load.

Every broken folder is a copy of a shipped trigger in a temporary folder (nothing in ``models/`` is touched).
"""

from __future__ import annotations

import json
import math
import pickle
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from cnet_env.experiments.cli import DamagedFileError
from training import evaluate as training_evaluate
from training import models
from training.checkpoints import (
    LEGACY_VEC_NORMALIZE_FILE,
    VEC_NORMALIZE_FILE,
    UntrustedModelWarning,
    latest_checkpoint,
    load_vec_normalize,
    save_snapshot,
)
from training.evaluate import evaluate_loaded, load_run

pytestmark = [
    pytest.mark.skipif("ppo_n2_aloha_load0.6" not in models.list_models(), reason="needs the shipped trigger"),
    # most folders here are copies outside models/: their one warning each is checked on its own below
    pytest.mark.filterwarnings("ignore::training.checkpoints.UntrustedModelWarning"),
]

#: The trigger copied into the broken folders: N = 2, 8 frames, trained to load budget 0.6 (calibrated offset).
NAME = "ppo_n2_aloha_load0.6"


def copy_trigger(where: Path, name: str = NAME) -> Path:
    """A copy of a shipped trigger folder at ``where/name``."""
    return Path(shutil.copytree(models.MODELS_DIR / name, where / name))


def legacy_pickle(folder: Path) -> Path:
    """Replace a snapshot's JSON statistics by the pickle an earlier version wrote (``VecNormalize.save``)."""
    stats = load_vec_normalize(folder / VEC_NORMALIZE_FILE)
    path = folder / LEGACY_VEC_NORMALIZE_FILE
    path.write_bytes(pickle.dumps(stats))
    (folder / VEC_NORMALIZE_FILE).unlink()
    return path


class _RunsCode:
    """A pickle that creates a marker file when it is loaded: what a crafted vecnormalize.pkl can do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[Path]]:
        return (Path.touch, (self.marker,))


# ======================================================================================== item 2: export
def test_export_refuses_names_outside_models_and_keeps_the_bystander(tmp_path, monkeypatch, capsys):
    """``export RUN .. --overwrite`` once passed the name check and removed the folder above models/ (the
    repository root through the CLI); now every name that is not a plain folder name is refused."""
    repo = tmp_path / "repo"
    (repo / "models").mkdir(parents=True)
    bystander = repo / "bystander.txt"
    bystander.write_text("not the command's")
    run = copy_trigger(tmp_path / "runs")
    monkeypatch.setattr(models, "MODELS_DIR", repo / "models")
    with pytest.raises(SystemExit) as exit_info:
        models.main(["export", str(run), "..", "--overwrite"])
    assert exit_info.value.code == 2
    assert "plain folder name" in capsys.readouterr().err
    for name in ("", ".", "..", "a/b", "../x", str(tmp_path / "abs"), ".hidden", "a\\b", "x y"):
        with pytest.raises(ValueError, match="plain folder name"):
            models.export_run(run, name, models_dir=repo / "models", overwrite=True)
    assert bystander.read_text() == "not the command's"
    assert sorted(p.name for p in repo.iterdir()) == ["bystander.txt", "models"]
    assert list((repo / "models").iterdir()) == []


def test_overwrite_replaces_only_an_exported_trigger(tmp_path):
    """--overwrite deletes only the files an export wrote: a trigger folder that also holds another file, a
    folder that is no trigger, or a link are refused, and what they hold stays."""
    out = tmp_path / "models"
    run = copy_trigger(tmp_path / "runs")
    target = models.export_run(run, "mine", models_dir=out)
    sums = models.read_manifest(out)
    assert sorted(sums) == sorted(f"mine/{p.relative_to(target).as_posix()}" for p in target.rglob("*") if p.is_file())
    assert models.check_manifest(out) == []
    notes = target / "final" / "notes.txt"
    notes.write_text("mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        models.export_run(run, "mine", models_dir=out, overwrite=True)
    assert notes.read_text() == "mine" and (target / "final" / "model.zip").is_file()
    notes.unlink()
    (target / "scratch").mkdir()  # an empty folder of someone else's is not the export's either
    with pytest.raises(FileExistsError, match="scratch"):
        models.export_run(run, "mine", models_dir=out, overwrite=True)
    (target / "scratch").rmdir()
    (target / "summary.json").write_text("{}")  # an exported file, changed: replaced by the new export
    assert models.export_run(run, "mine", models_dir=out, overwrite=True) == target
    assert (target / "summary.json").read_bytes() == (run / "summary.json").read_bytes()
    assert models.check_manifest(out) == []
    other = out / "other"
    other.mkdir()
    (other / "data.csv").write_text("1,2")
    with pytest.raises(FileExistsError, match="not a folder of an exported trigger"):
        models.export_run(run, "other", models_dir=out, overwrite=True)
    (out / "link").symlink_to(tmp_path / "runs")
    with pytest.raises(FileExistsError, match="link"):
        models.export_run(run, "link", models_dir=out, overwrite=True)
    assert (other / "data.csv").read_text() == "1,2" and (tmp_path / "runs" / NAME / "config.json").is_file()


# ======================================================================================== item 6: broken folders
def test_missing_statistics_are_refused(tmp_path, capsys):
    """Without its VecNormalize statistics the network reads unnormalised inputs (J = 30 instead of 1.57): the
    load is refused, naming the file."""
    folder = copy_trigger(tmp_path)
    (folder / "final" / VEC_NORMALIZE_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=VEC_NORMALIZE_FILE) as info:
        load_run(folder)
    assert str(folder / "final" / VEC_NORMALIZE_FILE) in str(info.value)
    with pytest.raises(SystemExit) as exit_info:
        training_evaluate.main([str(folder), "--n-copies", "2", "--no-progress"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert str(folder / "final" / VEC_NORMALIZE_FILE) in err and "Traceback" not in err


def test_missing_calibration_is_refused(tmp_path):
    """A final snapshot trained to a load budget without its decision.json would take offset 0 (another load):
    its deterministic policy is refused, naming the file; the stochastic one needs no offset."""
    folder = copy_trigger(tmp_path)
    path = folder / "final" / "decision.json"
    path.unlink()
    with pytest.raises(FileNotFoundError, match="decision.json") as info:
        models.load_trigger(folder)
    assert str(path) in str(info.value)
    policy, _ = models.load_trigger(folder, deterministic=False)
    assert not policy.deterministic


@pytest.mark.parametrize("text", ['{"logit_offset": NaN}', '{"logit_offset": "abc"}', '{"logit_offset": null}',
                                  '{"logit_offset": true}', '{"logit_offset": Infinity}', '{"offset": 1.0}',
                                  '{"logit_offset": -0.2'])
def test_bad_logit_offset_names_its_file(tmp_path, text):
    """NaN never sends (every comparison is False), "abc" failed deep inside: each is an error naming the file."""
    folder = copy_trigger(tmp_path)
    path = folder / "final" / "decision.json"
    path.write_text(text)
    with pytest.raises(DamagedFileError) as info:
        load_run(folder)
    assert info.value.path == path


def test_config_that_does_not_describe_the_network_is_refused(tmp_path):
    """frame_stack 1 in config.json of a model trained on 8 frames zero-padded the input: refused, naming
    config.json; statistics of another width are refused naming theirs."""
    folder = copy_trigger(tmp_path)
    config_path = folder / "config.json"
    data = json.loads(config_path.read_text())
    data["train"]["frame_stack"] = 1
    config_path.write_text(json.dumps(data))
    with pytest.raises(DamagedFileError, match="frame_stack 1") as info:
        load_run(folder)
    assert info.value.path == config_path
    data["train"]["frame_stack"] = 8
    config_path.write_text(json.dumps(data))
    stats_path = folder / "final" / VEC_NORMALIZE_FILE
    stats = json.loads(stats_path.read_text())
    for key in ("mean", "var"):
        stats["obs_rms"][key] = stats["obs_rms"][key][:9]
    stats["obs_shape"] = [9]
    stats_path.write_text(json.dumps(stats))
    with pytest.raises(DamagedFileError, match="9 columns") as info:
        load_run(folder)
    assert info.value.path == stats_path


@pytest.mark.parametrize("damage", ["truncate", "drop_stats"])
def test_damaged_newest_checkpoint_falls_back_to_the_older(tmp_path, capsys, damage):
    """A truncated newest model.zip (a disk that filled during the save) counts as incomplete, as a missing file
    does: the older intact checkpoint is used, with a warning naming the damaged one."""
    run = copy_trigger(tmp_path)
    checkpoints = run / "checkpoints"
    older, newest = checkpoints / "step_000000001000", checkpoints / "step_000000002000"
    for folder in (older, newest):
        shutil.copytree(run / "final", folder)
    (checkpoints / "latest.json").write_text(json.dumps({"folder": newest.name, "num_timesteps": 2000}))
    if damage == "truncate":
        data = (newest / "model.zip").read_bytes()
        (newest / "model.zip").write_bytes(data[: len(data) // 2])
    else:
        (newest / VEC_NORMALIZE_FILE).unlink()
    assert latest_checkpoint(run) == older
    err = capsys.readouterr().err
    assert str(newest) in err and ("model.zip" if damage == "truncate" else VEC_NORMALIZE_FILE) in err
    assert load_run(run, "latest").snapshot == older


def test_far_more_agents_than_trained_warns(tmp_path, monkeypatch):
    """Evaluated at more than N_AGENTS_WARN_FACTOR times its training N, a policy sees a channel it never saw
    (the warning comes before the evaluation, which is replaced by a stub that records its system)."""
    run = load_run(copy_trigger(tmp_path))
    factor = training_evaluate.N_AGENTS_WARN_FACTOR
    systems = []
    monkeypatch.setattr(training_evaluate, "evaluate", lambda policy, config, **kwargs: systems.append(config))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        evaluate_loaded(run, overrides={"n_agents": factor * 2})
    assert not [w for w in caught if "times the N = 2" in str(w.message)]
    with pytest.warns(UserWarning, match=f"n_agents {factor * 2 + 1} is .* times the N = 2"):
        evaluate_loaded(run, overrides={"n_agents": factor * 2 + 1})
    assert [config.n_agents for config in systems] == [factor * 2, factor * 2 + 1]


def test_sizes_beyond_memory_are_refused_before_allocating(tmp_path, monkeypatch, capsys):
    """The arrays' lower bound is compared with the memory available before the system is built or anything
    allocated (the evaluation itself is replaced by a tripwire)."""
    run = load_run(copy_trigger(tmp_path))

    def tripwire(*args, **kwargs):
        raise AssertionError("the evaluation started")

    monkeypatch.setattr(training_evaluate, "evaluate", tripwire)
    with pytest.raises(ValueError, match=r"n_agents 2 × n_copies 1000000000000 need at least .* GiB"):
        evaluate_loaded(run, n_copies=10**12)  # petabytes on any machine
    # with 1 MiB available, 100 agents × 128 copies (tens of MB) do not fit either
    monkeypatch.setattr(training_evaluate, "_available_memory", lambda: 2**20)
    with pytest.raises(ValueError, match="lower --n-agents or --n-copies"):
        evaluate_loaded(run, n_copies=128, overrides={"n_agents": 100})
    with pytest.raises(SystemExit) as exit_info:
        training_evaluate.main([str(run.snapshot.parent), "--n-agents", "100", "--no-progress"])
    assert exit_info.value.code == 2 and "--n-agents" in capsys.readouterr().err


# ======================================================================================== item 7: trust
def test_manifest_lists_every_shipped_file_with_its_sum():
    """models/SHA256SUMS names every file of every shipped trigger (and nothing else) with its right sum; the
    statistics are JSON, no pickle is shipped."""
    names = models.list_models()
    sums = models.read_manifest()
    files = sorted(p.relative_to(models.MODELS_DIR).as_posix() for name in names
                   for p in (models.MODELS_DIR / name).rglob("*") if p.is_file())
    assert sorted(sums) == files
    assert {relative.split("/")[0] for relative in sums} == set(names)
    for name in names:
        kinds = [k for k, files in models.KIND_FILES.items() if (models.MODELS_DIR / name / files[0]).is_file()]
        assert len(kinds) == 1, (name, kinds)  # a network, a searched rule or a conditioned family: one of them
        others = {f for k, files in models.KIND_FILES.items() if k != kinds[0] for f in files}
        for relative in models.SHIPPED_FILES:
            # a network has no rule file, a searched rule no network; only searched rules and networks are
            # evaluated at their one system (a conditioned family runs at any N and L: no evaluation.json)
            if relative not in others and not (kinds[0] == "conditioned" and relative in (
                    "final/evaluation.json", "final/decision.json")):
                assert f"{name}/{relative}" in sums, (name, relative)
    assert not [f for f in files if f.endswith(".pkl")]
    assert models.check_manifest() == []
    assert models.main(["verify"]) == 0


def tampered_models(tmp_path: Path, monkeypatch) -> Path:
    """A models/ folder of one shipped trigger with the shipped manifest, standing in for MODELS_DIR."""
    root = tmp_path / "models"
    folder = copy_trigger(root)
    sums = {k: v for k, v in models.read_manifest().items() if k.startswith(f"{NAME}/")}
    (root / models.MANIFEST_FILE).write_text("".join(f"{v}  {k}\n" for k, v in sorted(sums.items())))
    monkeypatch.setattr(models, "MODELS_DIR", root)
    return folder


def test_shipped_copy_loads_and_a_tampered_file_is_refused(tmp_path, monkeypatch, capsys):
    """A byte changed in a shipped file fails its sum: the load is refused naming the file, and the CLI exits 2."""
    folder = tampered_models(tmp_path, monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UntrustedModelWarning)  # a verified folder loads without the warning
        models.load_trigger(NAME)
    path = folder / "final" / "model.zip"
    path.write_bytes(path.read_bytes() + b"\0")
    with pytest.raises(models.UntrustedModelError, match="differs from its SHA-256 sum") as info:
        models.load_trigger(NAME)
    assert info.value.path == path
    with pytest.raises(SystemExit) as exit_info:
        training_evaluate.main([str(folder), "--n-copies", "2", "--no-progress"])
    assert exit_info.value.code == 2 and str(path) in capsys.readouterr().err
    assert models.check_manifest(folder.parent) == [f"{NAME}/final/model.zip: differs from its sum in SHA256SUMS"]


def test_unlisted_pickle_in_models_is_refused_before_it_runs(tmp_path, monkeypatch):
    """A crafted vecnormalize.pkl put into a shipped folder (its JSON removed) would run code when unpickled: it is
    not listed, so it is refused and never read."""
    folder = tampered_models(tmp_path, monkeypatch)
    marker = tmp_path / "ran"
    (folder / "final" / VEC_NORMALIZE_FILE).unlink()
    (folder / "final" / LEGACY_VEC_NORMALIZE_FILE).write_bytes(pickle.dumps(_RunsCode(marker)))
    with pytest.raises(models.UntrustedModelError, match="is not listed"):
        models.load_trigger(NAME)
    assert not marker.exists()
    pickle.loads((folder / "final" / LEGACY_VEC_NORMALIZE_FILE).read_bytes())  # the crafted file does run code
    assert marker.exists()


def test_folder_outside_models_warns_once(tmp_path):
    """A run elsewhere loads with one UntrustedModelWarning per process; a snapshot this process wrote, none."""
    folder = copy_trigger(tmp_path)
    with pytest.warns(UntrustedModelWarning, match="not a shipped trigger") as caught:
        run = load_run(folder)
        load_run(folder)
    assert len([w for w in caught if issubclass(w.category, UntrustedModelWarning)]) == 1
    save_snapshot(folder / "final", run.model, run.vec_normalize, {"num_timesteps": int(run.model.num_timesteps)})
    second = copy_trigger(tmp_path / "second")
    shutil.rmtree(second / "final")
    shutil.copytree(folder / "final", second / "final")
    save_snapshot(second / "final", run.model, run.vec_normalize, {"num_timesteps": int(run.model.num_timesteps)})
    (second / "final" / "decision.json").write_text(json.dumps(run.decision))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UntrustedModelWarning)
        load_run(second)


def test_statistics_are_json_and_read_back_exactly(tmp_path):
    """A snapshot's statistics are written as JSON (no pickle) and read back to the same doubles; an old folder
    with only vecnormalize.pkl still loads to the same policy; a damaged JSON names its file."""
    folder = copy_trigger(tmp_path)
    run = load_run(folder)
    saved = save_snapshot(tmp_path / "snapshot", run.model, run.vec_normalize, {"num_timesteps": 1})
    assert sorted(p.name for p in saved.iterdir()) == ["model.zip", "progress.json", VEC_NORMALIZE_FILE]
    again = load_vec_normalize(saved)
    for key in ("obs_rms", "ret_rms"):
        old, new = getattr(run.vec_normalize, key), getattr(again, key)
        assert np.array_equal(old.mean, new.mean) and np.array_equal(old.var, new.var) and old.count == new.count
    for key in ("norm_obs", "norm_reward", "clip_obs", "clip_reward", "gamma", "epsilon"):
        assert getattr(again, key) == getattr(run.vec_normalize, key), key
    legacy = copy_trigger(tmp_path / "legacy")
    legacy_pickle(legacy / "final")
    old_run = load_run(legacy)
    obs = np.random.default_rng(0).normal(size=(3, 2, 9))
    policy = training_evaluate.SB3BatchedPolicy.from_run(run)
    old_policy = training_evaluate.SB3BatchedPolicy.from_run(old_run)
    config = run.env_config
    policy.reset(config, 3), old_policy.reset(config, 3)
    assert np.array_equal(policy.logits(obs), old_policy.logits(obs))
    exported = models.export_run(legacy, "converted", models_dir=tmp_path / "models")
    assert (exported / "final" / VEC_NORMALIZE_FILE).is_file()
    assert not (exported / "final" / LEGACY_VEC_NORMALIZE_FILE).exists()
    stats = saved / VEC_NORMALIZE_FILE
    stats.write_text(stats.read_text().replace('"var": [', '"var": [-1.0, ', 1))
    with pytest.raises(DamagedFileError) as info:
        load_vec_normalize(saved)
    assert info.value.path == stats


def test_rescore_sets_a_new_seed_beside_the_stored_evaluation(monkeypatch, capsys):
    """``training.models rescore``: the stored evaluation's settings with the new seed, z in combined standard
    errors, exit status 1 for |z| >= 3 and 2 for an unknown name (the evaluation itself is stubbed: its numbers
    are the stored ones moved by a known amount)."""
    import training.evaluate

    stored = json.loads((models.MODELS_DIR / NAME / "final" / "evaluation.json").read_text())
    calls = []

    def fake_evaluate_run(folder, *, n_copies, rel_stderr, seed, max_steps):
        calls.append((n_copies, rel_stderr, seed, max_steps))
        return {"normalized_cost": stored["normalized_cost"] + shift * math.hypot(stored["stderr"], stored["stderr"]),
                "stderr": stored["stderr"], "load": stored["load"]}

    monkeypatch.setattr(training.evaluate, "evaluate_run", fake_evaluate_run)
    for shift, status in ((1.0, 0), (3.5, 1)):
        row = models.rescore(NAME, 99)
        assert row["z"] == pytest.approx(shift, rel=1e-9) and row["seed"] == 99
        assert models.main(["rescore", NAME, "--seed", "99"]) == status
    assert calls[0] == (stored["n_copies"], stored["target_rel_stderr"], 99, stored["max_steps"])
    assert "z +3.50" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        models.main(["rescore", "no_such_trigger"])
    assert exc.value.code == 2
