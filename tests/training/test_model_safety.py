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

from benchmarks.attack import crafted_model_zip
from cnet_env.experiments.files import DamagedFileError
from training import evaluate as training_evaluate
from training import manifest, memory, models, run_kinds, sb3_run
from training.checkpoints import (
    LEGACY_VEC_NORMALIZE_FILE,
    VEC_NORMALIZE_FILE,
    UntrustedModelWarning,
    latest_checkpoint,
    load_vec_normalize,
    save_snapshot,
)
from training.evaluate import evaluate_loaded
from training.sb3_run import load_run

pytestmark = [
    pytest.mark.skipif("ppo_n2_aloha_load0.6" not in manifest.list_models(), reason="needs the shipped trigger"),
    # most folders here are copies outside models/: their one warning each is checked on its own below
    pytest.mark.filterwarnings("ignore::training.checkpoints.UntrustedModelWarning"),
]

#: The trigger copied into the broken folders: N = 2, 8 frames, trained to load budget 0.6 (calibrated offset).
NAME = "ppo_n2_aloha_load0.6"


def copy_trigger(where: Path, name: str = NAME) -> Path:
    """A copy of a shipped trigger folder at ``where/name``."""
    return Path(shutil.copytree(manifest.MODELS_DIR / name, where / name))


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
    monkeypatch.setattr(manifest, "MODELS_DIR", repo / "models")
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
    sums = manifest.read_manifest(out)
    assert sorted(sums) == sorted(f"mine/{p.relative_to(target).as_posix()}" for p in target.rglob("*") if p.is_file())
    assert manifest.check_manifest(out) == []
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
    assert manifest.check_manifest(out) == []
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
    monkeypatch.setattr(memory, "_available_memory", lambda: 2**20)
    with pytest.raises(ValueError, match="lower --n-agents or --n-copies"):
        evaluate_loaded(run, n_copies=128, overrides={"n_agents": 100})
    with pytest.raises(SystemExit) as exit_info:
        training_evaluate.main([str(run.snapshot.parent), "--n-agents", "100", "--no-progress"])
    assert exit_info.value.code == 2 and "--n-agents" in capsys.readouterr().err


# ======================================================================================== item 7: trust
def test_manifest_lists_every_shipped_file_with_its_sum():
    """models/SHA256SUMS names every file of every shipped trigger (and nothing else) with its right sum; the
    statistics are JSON, no pickle is shipped."""
    names = manifest.list_models()
    sums = manifest.read_manifest()
    files = sorted(p.relative_to(manifest.MODELS_DIR).as_posix() for name in names
                   for p in (manifest.MODELS_DIR / name).rglob("*") if p.is_file())
    assert sorted(sums) == files
    assert {relative.split("/")[0] for relative in sums} == set(names)
    for name in names:
        kind = run_kinds.run_kind(manifest.MODELS_DIR / name)  # a network, a searched rule or a conditioned family
        assert kind.files and (manifest.MODELS_DIR / name / "final" / kind.files[0]).is_file(), (name, kind.name)
        others = {f"final/{f}" for other in run_kinds.RUN_KINDS for f in other.files} - {
            f"final/{f}" for f in kind.files}
        for relative in models.SHIPPED_FILES:
            # a network has no rule file, a searched rule no network; only searched rules and networks are
            # evaluated at their one system (a conditioned family runs at any N and L: no evaluation.json)
            if relative not in others and not (kind.name == "generalist" and relative in (
                    "final/evaluation.json", "final/decision.json")):
                assert f"{name}/{relative}" in sums, (name, relative)
    assert not [f for f in files if f.endswith(".pkl")]
    assert manifest.check_manifest() == []
    assert models.main(["verify"]) == 0


def tampered_models(tmp_path: Path, monkeypatch) -> Path:
    """A models/ folder of one shipped trigger with the shipped manifest, standing in for MODELS_DIR."""
    root = tmp_path / "models"
    folder = copy_trigger(root)
    sums = {k: v for k, v in manifest.read_manifest().items() if k.startswith(f"{NAME}/")}
    (root / manifest.MANIFEST_FILE).write_text("".join(f"{v}  {k}\n" for k, v in sorted(sums.items())))
    monkeypatch.setattr(manifest, "MODELS_DIR", root)
    return folder


def test_shipped_copy_loads_and_a_tampered_file_is_refused(tmp_path, monkeypatch, capsys):
    """A byte changed in a shipped file fails its sum: the load is refused naming the file, and the CLI exits 2."""
    folder = tampered_models(tmp_path, monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UntrustedModelWarning)  # a verified folder loads without the warning
        models.load_trigger(NAME)
    path = folder / "final" / "model.zip"
    path.write_bytes(path.read_bytes() + b"\0")
    with pytest.raises(manifest.UntrustedModelError, match="differs from its SHA-256 sum") as info:
        models.load_trigger(NAME)
    assert info.value.path == path
    with pytest.raises(SystemExit) as exit_info:
        training_evaluate.main([str(folder), "--n-copies", "2", "--no-progress"])
    assert exit_info.value.code == 2 and str(path) in capsys.readouterr().err
    assert manifest.check_manifest(folder.parent) == [f"{NAME}/final/model.zip: differs from its sum in SHA256SUMS"]


def test_unlisted_pickle_in_models_is_refused_before_it_runs(tmp_path, monkeypatch):
    """A crafted vecnormalize.pkl put into a shipped folder (its JSON removed) would run code when unpickled: it is
    not listed, so it is refused and never read."""
    folder = tampered_models(tmp_path, monkeypatch)
    marker = tmp_path / "ran"
    (folder / "final" / VEC_NORMALIZE_FILE).unlink()
    (folder / "final" / LEGACY_VEC_NORMALIZE_FILE).write_bytes(pickle.dumps(_RunsCode(marker)))
    with pytest.raises(manifest.UntrustedModelError, match="is not listed"):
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
    policy = sb3_run.SB3BatchedPolicy.from_run(run)
    old_policy = sb3_run.SB3BatchedPolicy.from_run(old_run)
    config = run.env_config
    policy.reset(config, 3), old_policy.reset(config, 3)
    assert np.array_equal(policy.logits(obs), old_policy.logits(obs))
    with pytest.raises(manifest.UntrustedModelError, match="trust-pickle"):  # converting it unpickles it
        models.export_run(legacy, "converted", models_dir=tmp_path / "models")
    exported = models.export_run(legacy, "converted", models_dir=tmp_path / "models", trust_pickle=True)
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
    stored = json.loads((manifest.MODELS_DIR / NAME / "final" / "evaluation.json").read_text())
    calls = []

    def fake_evaluate_run(folder, *, n_copies, rel_stderr, seed, max_steps):
        calls.append((n_copies, rel_stderr, seed, max_steps))
        return {"normalized_cost": stored["normalized_cost"] + shift * math.hypot(stored["stderr"], stored["stderr"]),
                "stderr": stored["stderr"], "load": stored["load"]}

    monkeypatch.setattr(models, "evaluate_run", fake_evaluate_run)
    for shift, status in ((1.0, 0), (3.5, 1)):
        row = models.rescore(NAME, 99)
        assert row["z"] == pytest.approx(shift, rel=1e-9) and row["seed"] == 99
        assert models.main(["rescore", NAME, "--seed", "99"]) == status
    assert calls[0] == (stored["n_copies"], stored["target_rel_stderr"], 99, stored["max_steps"])
    assert "z +3.50" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        models.main(["rescore", "no_such_trigger"])
    assert exc.value.code == 2


# ======================================================================================== links inside models/
@pytest.mark.parametrize("link", ["model.zip", "folder", "final"])
def test_a_link_inside_models_is_refused_before_it_runs(tmp_path, monkeypatch, capsys, link):
    """``final/model.zip``, ``final/`` or the whole trigger folder replaced by a link to a crafted copy elsewhere:
    the resolved file lay outside models/, so it only warned and then unpickled the crafted file. Every load path
    (load_trigger, load_run, training.evaluate, rescore) refuses it before anything is read, verify names the link;
    the same crafted file loaded from a folder of its own does run code."""
    folder = tampered_models(tmp_path, monkeypatch)
    marker = tmp_path / "ran"
    elsewhere = copy_trigger(tmp_path / "elsewhere")
    crafted = crafted_model_zip(folder / "final" / "model.zip", elsewhere / "final" / "model.zip", marker)
    if link == "model.zip":
        (folder / "final" / "model.zip").unlink()
        (folder / "final" / "model.zip").symlink_to(crafted)
    elif link == "final":
        shutil.rmtree(folder / "final")
        (folder / "final").symlink_to(elsewhere / "final")
    else:
        shutil.rmtree(folder)
        folder.symlink_to(elsewhere)
    with pytest.raises(manifest.UntrustedModelError, match="symbolic link"):
        models.load_trigger(NAME)
    with pytest.raises(manifest.UntrustedModelError, match="symbolic link"):
        load_run(manifest.MODELS_DIR / NAME)
    with pytest.raises(SystemExit) as exit_info:
        training_evaluate.main([str(folder), "--n-copies", "2", "--no-progress"])
    assert exit_info.value.code == 2 and "symbolic link" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        models.main(["rescore", NAME])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "symbolic link" in err and "Traceback" not in err
    assert not marker.exists()
    problems = manifest.check_manifest(manifest.MODELS_DIR)
    assert any("symbolic link" in line for line in problems), problems
    assert models.main(["verify"]) == 1
    load_run(elsewhere)  # with its warning (ignored here): the crafted file is unpickled, and does run code
    assert marker.exists()


# ======================================================================================== export of an untrusted run
def test_export_of_a_run_never_shipped_warns_and_a_pickle_needs_the_flag(tmp_path, capsys):
    """Export once wrote any run's sums into SHA256SUMS without a word, after which its pickle loaded silently. A
    copy of a shipped trigger (every sum already listed) exports as before; a model.zip not listed is refused
    without --trust-pickle (nothing written), and exported with it, with a warning naming the files; a searched
    rule (plain JSON) not listed exports with the warning alone."""
    out = tmp_path / "models"
    with warnings.catch_warnings():
        warnings.simplefilter("error", UntrustedModelWarning)
        models.export_run(copy_trigger(tmp_path / "shipped"), "copy", models_dir=out)
    run = copy_trigger(tmp_path / "runs")
    model = run / "final" / "model.zip"
    model.write_bytes(model.read_bytes() + b"\0")  # another network: a run that was never shipped
    before = (out / manifest.MANIFEST_FILE).read_text()
    with pytest.raises(manifest.UntrustedModelError, match="trust-pickle") as info:
        models.export_run(run, "mine", models_dir=out)
    assert info.value.path == model
    assert not (out / "mine").exists() and (out / manifest.MANIFEST_FILE).read_text() == before
    assert sorted(p.name for p in out.iterdir()) == [manifest.MANIFEST_FILE, "copy"]  # no temporary folder left
    with pytest.warns(UntrustedModelWarning, match="final/model.zip") as caught:
        models.export_run(run, "mine", models_dir=out, trust_pickle=True)
    assert "summary.json" not in str(caught[0].message)  # the files of the shipped trigger it was copied from
    assert manifest.read_manifest(out)["mine/final/model.zip"] == manifest.file_sha256(model)
    rule = copy_trigger(tmp_path / "rules", "n2_aloha_load0.6")
    path = rule / "final" / "trigger.json"
    path.write_text(path.read_text().replace('"carry": ', '"carry": 0.125, "old_carry": ', 1))
    with pytest.warns(UntrustedModelWarning, match="final/trigger.json"):
        models.export_run(rule, "rule", models_dir=out)
    assert manifest.check_manifest(out) == []


def test_export_cli_warns_on_one_line_and_refuses_a_pickle(tmp_path, monkeypatch, capsys):
    """Through the CLI: exit status 2 and the flag named for a pickle, a one-line warning with --trust-pickle."""
    run = copy_trigger(tmp_path / "runs")
    monkeypatch.setattr(manifest, "MODELS_DIR", tmp_path / "models")
    model = run / "final" / "model.zip"
    model.write_bytes(model.read_bytes() + b"\0")
    with pytest.raises(SystemExit) as exit_info:
        models.main(["export", str(run), "mine"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "--trust-pickle" in err and "Traceback" not in err
    assert not (tmp_path / "models" / "mine").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("always", UntrustedModelWarning)  # this module ignores it elsewhere
        assert models.main(["export", str(run), "mine", "--trust-pickle"]) == 0
    err = capsys.readouterr().err
    assert err.startswith(f"{models.PROG}: warning: {run} is not a shipped trigger") and err.count("\n") == 1


# ======================================================================================== list with a broken folder
def test_list_names_a_broken_folder_and_lists_the_others(tmp_path, monkeypatch, capsys):
    """A damaged config.json, a damaged evaluation.json or a folder without config.json made ``list`` crash or
    vanish silently: the others are listed, each broken one named on stderr, and the exit status is 1."""
    root = tmp_path / "models"
    for name in (NAME, "n2_aloha_load0.6", "n6_aloha_load0.4", "n12_aloha_load0.8"):
        copy_trigger(root, name)
    monkeypatch.setattr(manifest, "MODELS_DIR", root)
    assert models.main(["list"]) == 0
    good = capsys.readouterr().out.splitlines()
    assert len(good) == 4
    (root / "n2_aloha_load0.6" / "config.json").write_text('{"train": ')
    (root / "n6_aloha_load0.4" / "final" / "evaluation.json").write_text('{"normalized_cost": "abc"}')
    (root / "n12_aloha_load0.8" / "config.json").unlink()
    assert models.main(["list"]) == 1
    captured = capsys.readouterr()
    assert captured.out.splitlines() == [good[3]]  # ppo_n2_aloha_load0.6, last in name order
    for name in ("n2_aloha_load0.6/config.json", "n6_aloha_load0.4/final/evaluation.json", "n12_aloha_load0.8"):
        assert name in captured.err, name
    assert "Traceback" not in captured.err


def test_an_unknown_name_points_to_the_list_command(capsys):
    with pytest.raises(SystemExit):
        models.main(["rescore", "no_such_trigger"])
    err = capsys.readouterr().err
    assert "(python -m training.models list)" in err and "python -m python -m" not in err


# ======================================================================================== rule files and folders
SEARCHED = "n2_aloha_load0.6"


@pytest.mark.parametrize(("field", "edit", "named"), [
    ("log_factors", lambda v: v[:-1], "log_factors must hold one value per knot"),  # was an IndexError
    ("log_factors", lambda v: [*v, 0.5], "log_factors must hold one value per knot"),  # was ignored
    ("knots_tau", lambda v: v[:-1], "log_factors must hold one value per knot"),  # was another rule
    ("log_delta", lambda v: 1e6, "log_delta must be in"),  # was an OverflowError
    ("log_delta", lambda v: True, "log_delta must be a real number"),  # was read as 1.0
    ("log_factors", lambda v: [True, *v[1:]], r"log_factors\[0\] must be a real number"),
    ("carry", lambda v: float("inf"), "carry must be finite"),
    ("knots_tau", lambda v: "0 0.5 1", "knots_tau must be a list"),
    ("backoff", lambda v: False, "backoff must be a real number"),
])
def test_a_damaged_rule_file_is_refused_naming_it(tmp_path, capsys, field, edit, named):
    """Every damaged trigger.json is refused when it is read, naming the file and the field, before any evaluation;
    the CLI exits 2 with one line."""
    folder = copy_trigger(tmp_path, SEARCHED)
    path = folder / "final" / "trigger.json"
    rule = json.loads(path.read_text())
    rule[field] = edit(rule[field])
    path.write_text(json.dumps(rule))  # json.dumps writes Infinity for inf, as a careless writer would
    with pytest.raises(DamagedFileError, match=named) as info:
        run_kinds.load_trained(folder)
    assert info.value.path == path
    with pytest.raises(SystemExit) as exit_info:
        training_evaluate.main([str(folder), "--n-copies", "2", "--max-steps", "100", "--no-progress"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and str(path) in err and "Traceback" not in err


@pytest.mark.parametrize(("field", "edit", "named"), [
    ("shape_weights", lambda v: [[True, *v[0][1:]], *v[1:]], r"shape_weights\[0\]\[0\] must be a real number"),
    ("shape_weights", lambda v: [v[0][:-1], *v[1:]], "shape_weights must have rows of equal length"),
    ("log_delta_weights", lambda v: [float("nan"), *v[1:]], r"log_delta_weights\[0\] must be finite"),
    ("knots_tau", lambda v: [False, *v[1:]], r"knots_tau\[0\] must be a real number"),
    ("backoff_tau", lambda v: True, "backoff_tau must be"),
])
def test_a_damaged_generalist_file_is_refused_naming_it(tmp_path, field, edit, named):
    """The generalist's generalist.json is checked the same way (a bool is not a weight)."""
    from training.generalist import load_generalist_run

    folder = copy_trigger(tmp_path, "generalist_aloha")
    path = folder / "final" / "generalist.json"
    data = json.loads(path.read_text())
    data[field] = edit(data[field])
    path.write_text(json.dumps(data))
    with pytest.raises(DamagedFileError, match=named) as info:
        load_generalist_run(folder)
    assert info.value.path == path


@pytest.mark.parametrize("name", [NAME, SEARCHED, "generalist_aloha"])
def test_a_missing_config_or_folder_is_named(tmp_path, capsys, name):
    """A folder without config.json was reported as "no model.zip in X/final", a missing folder too."""
    folder = copy_trigger(tmp_path, name)
    (folder / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json: no such file") as info:
        run_kinds.load_trained(folder)
    assert "model.zip" not in str(info.value)
    with pytest.raises(FileNotFoundError, match="no such folder") as info:
        run_kinds.load_trained(tmp_path / "nowhere")
    assert "model.zip" not in str(info.value)
    with pytest.raises(SystemExit) as exit_info:
        training_evaluate.main([str(folder), "--no-progress"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and str(folder / "config.json") in err and "model.zip" not in err
