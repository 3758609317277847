"""Faults a real steering run meets, in process (fast tier): damaged files, other settings on resume,
a full disk, a failing Hub. The SIGKILL matrix against the real CLI is tests/test_fault_matrix.py."""

from __future__ import annotations

import errno
import json

import pytest

from hub_server import hub_server  # noqa: F401  (fixture)
from lerobot_prefpi.steering import datasets as datasets_mod
from lerobot_prefpi.steering import rollout as rollout_mod
from test_steering_e2e import CountingSource, base, make_cfg, rankings_dir, run  # noqa: F401


@pytest.fixture(autouse=True)
def _fast_hub_retries(monkeypatch):
    monkeypatch.setattr(datasets_mod, "HUB_RETRY_DELAYS_S", (0.1, 0.1, 0.1))


def _with(cfg, **fields):
    for k, v in fields.items():
        setattr(cfg, k, v)
    return cfg


def one_iteration(base, out, **kw):
    cfg = make_cfg(base, out, **kw)
    cfg.iterations = 1
    return cfg


def test_damaged_files_are_named_and_nothing_is_lost(base, tmp_path, monkeypatch):  # noqa: F811
    from lerobot_prefpi.steering.loop import SteeringRun

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    with monkeypatch.context() as m:  # the run stops right after the ranking was written
        m.setattr(SteeringRun, "_select", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("stop")))
        with pytest.raises(RuntimeError, match="stop"):
            run(one_iteration(base, out), src)
    ranking = out / "iter_000" / "ranking.json"
    good = ranking.read_text()
    ranking.write_text(good[: len(good) // 2])  # hand-edited / truncated
    with pytest.raises(ValueError, match=r"iter_000/ranking\.json is damaged: not valid JSON"):
        run(one_iteration(base, out, resume=True), src)
    assert ranking.read_text() == good[: len(good) // 2]  # left as found: a person's labels
    ranking.write_text(good)
    (out / "state.json").write_text("{")
    with pytest.raises(ValueError, match=r"state\.json is damaged"):
        run(one_iteration(base, out, resume=True), src)
    assert src.calls == 1  # never asked again


def test_a_damaged_episode_is_set_aside_and_rolled_out_again(base, tmp_path):  # noqa: F811
    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    cfg = one_iteration(base, out)
    with pytest.MonkeyPatch.context() as m:  # stop after the rollouts: the ranking file is missing
        m.setattr(src, "rank", lambda *a, **k: (_ for _ in ()).throw(RuntimeError("stop")))
        with pytest.raises(RuntimeError, match="stop"):
            run(cfg, src)
    rollouts = out / "iter_000" / "rollouts"
    npz = rollouts / "ep_0002.npz"
    data = npz.read_bytes()
    npz.write_bytes(data[: len(data) // 3])
    assert rollout_mod.finished_episodes(rollouts) == [0, 1, 3]
    assert (rollouts / "damaged" / "ep_0002.npz").read_bytes() == data[: len(data) // 3]  # kept, not deleted
    history = run(one_iteration(base, out, resume=True), src)
    assert history[0]["rollouts"] == 4 and rollout_mod.finished_episodes(rollouts) == [0, 1, 2, 3]


def test_resume_with_other_settings_is_refused(base, tmp_path):  # noqa: F811
    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    run(one_iteration(base, out), src)
    with pytest.raises(ValueError, match=r"other settings \(rollouts: was 4, now 6.*top_fraction: was 0\.4, now 0\.5"):
        run(_with(one_iteration(base, out, resume=True, top_fraction=0.5), rollouts=6), src)
    changed = one_iteration(base, out, resume=True)
    changed.train.reference_weight = 1.0
    with pytest.raises(ValueError, match=r"other settings \(train.reference_weight: was 0.0, now 1.0"):
        run(changed, src)
    with pytest.raises(ValueError, match=r"other settings \(uncond_window: was null, now 1\)"):
        run(_with(one_iteration(base, out, resume=True), uncond_window=1), src)
    run(_with(one_iteration(base, out, resume=True, eval_rollouts=0), n_envs=1), src)  # these may change


def test_a_run_started_before_an_upgrade_resumes_while_the_new_settings_keep_their_defaults(base, tmp_path):  # noqa: F811
    """Settings (and fields of settings) a later version added are unchanged at their defaults on resume;
    set otherwise they are refused, named."""
    from lerobot_prefpi.io import atomic_write_json, read_json

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    run(one_iteration(base, out), src)
    state = read_json(out / "state.json")
    del state["settings"]["train.reference_cond_weight"]  # as an older version wrote it
    del state["settings"]["sampler"]
    atomic_write_json(out / "state.json", state)
    run(one_iteration(base, out, resume=True), src)
    newer = one_iteration(base, out, resume=True)
    newer.train.reference_cond_weight = 0.3
    with pytest.raises(ValueError, match=r"other settings \(train.reference_cond_weight: was not recorded "
                                         r"\(its default\), now 0.3\)"):
        run(newer, src)
    state = read_json(out / "state.json")
    state["settings"].pop("sampler", None)
    atomic_write_json(out / "state.json", state)
    held = one_iteration(base, out, resume=True)
    held.sampler.join_hold = 4
    with pytest.raises(ValueError, match=r"other settings \(sampler: was not recorded \(its default\), "
                                         r"now \{\"join_hold\": 4\}\)"):
        run(held, src)
    # an older version recorded join_hold with the guidance: it resumes as the sampler's
    state["settings"]["guidance"]["join_hold"] = 4
    atomic_write_json(out / "state.json", state)
    run(held, src)
    with pytest.raises(ValueError, match=r"other settings \(sampler: was \{\"join_hold\": 4\}, now "
                                         r"\{\"join_hold\": 0\}\)"):
        run(one_iteration(base, out, resume=True), src)
    # another guidance type at its defaults is still a change, though its extra fields are new to the state
    from lerobot_prefpi.policy.guidance import APGConfig
    other = one_iteration(base, out, resume=True)
    other.guidance = APGConfig(**{k: getattr(other.guidance, k) for k in ("scale", "start", "stop", "schedule")})
    with pytest.raises(ValueError, match=r"other settings \(guidance: was .*\"norm_threshold\": 1\.0"):
        run(other, src)


def test_no_space_left_is_one_clear_line_and_the_run_resumes(base, tmp_path, monkeypatch, capsys):  # noqa: F811
    from lerobot_prefpi.scripts import cli

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    real = rollout_mod.atomic_write_npz
    calls = {"n": 0}

    def full_disk(path, arrays):
        calls["n"] += 1
        if calls["n"] > 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, arrays)

    monkeypatch.setattr(rollout_mod, "atomic_write_npz", full_disk)
    with pytest.raises(SystemExit) as e:
        cli.run(lambda: run(one_iteration(base, out), src), "lerobot-prefpi-steer")
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no space left on device writing" in err and "ep_0002.npz" in err
    assert "--resume=true" in err and "Traceback" not in err
    rollouts = out / "iter_000" / "rollouts"
    assert rollout_mod.finished_episodes(rollouts) == [0, 1]
    assert not list(rollouts.glob(".*.tmp"))  # no torn leftovers
    monkeypatch.setattr(rollout_mod, "atomic_write_npz", real)
    run(one_iteration(base, out, resume=True), src)
    assert rollout_mod.finished_episodes(rollouts) == [0, 1, 2, 3] and src.calls == 1


@pytest.mark.parametrize("fault", ["500", "429", "drop"])
def test_a_failing_hub_is_retried_or_stops_with_the_local_data_intact(base, tmp_path, hub_server, fault):  # noqa: F811
    from lerobot_prefpi.steering.loop import PushError

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    cfg = one_iteration(base, out)
    cfg.dataset.repo_id, cfg.dataset.push_to_hub = "prefpi-user/faults", True
    # transient: a couple of failures on the upload, which huggingface_hub's retry absorbs
    inject = {"500": lambda n: hub_server.fail_next(n, 500, match="/commit/"),
              "429": lambda n: hub_server.fail_next(n, 429, match="/commit/", headers={"Retry-After": "1"}),
              "drop": lambda n: hub_server.drop_next(n, match="/commit/")}[fault]
    inject(1)
    try:
        run(cfg, src)
        transient_ok = True
    except PushError:
        transient_ok = False
    assert transient_ok, f"{fault}: one transient failure stopped the run"
    if transient_ok:
        assert "iter_000" in hub_server.refs("prefpi-user/faults", "dataset")["branches"]
        return
    # not retried: the run stopped with the message; everything local is there
    assert (out / "iter_000" / "train.json").is_file() and not (out / "iter_000" / "push.json").exists()
    resumed = one_iteration(base, out, resume=True)
    resumed.dataset.repo_id, resumed.dataset.push_to_hub = "prefpi-user/faults", True
    run(resumed, src)
    assert "iter_000" in hub_server.refs("prefpi-user/faults", "dataset")["branches"] and src.calls == 1


def test_a_hub_that_keeps_failing_stops_the_run_with_how_to_push_again(base, tmp_path, hub_server):  # noqa: F811
    from lerobot_prefpi.steering.loop import PushError

    src = CountingSource(str(rankings_dir(tmp_path) / "iter_{iteration:03d}.json"))
    out = tmp_path / "run"
    cfg = one_iteration(base, out)
    cfg.dataset.repo_id, cfg.dataset.push_to_hub = "prefpi-user/faults", True
    hub_server.fail_next(1000, 500, match="/commit/")
    with pytest.raises(PushError, match=r"(?s)pushing iteration 0 .* failed.*Nothing local is lost.*--resume=true"):
        run(cfg, src)
    rollouts = sorted(p.name for p in (out / "iter_000" / "rollouts").glob("ep_*.npz"))
    assert len(rollouts) == 4 and (out / "iter_000" / "pretrained_model" / "model.safetensors").is_file()
    hub_server.faults.clear()
    resumed = one_iteration(base, out, resume=True)
    resumed.dataset.repo_id, resumed.dataset.push_to_hub = "prefpi-user/faults", True
    run(resumed, src)
    assert src.calls == 1 and json.loads((out / "iter_000" / "push.json").read_text())["dataset"] == "iter_000"


def test_a_dataset_whose_features_differ_from_the_policys_is_named(tmp_path):
    from helpers import features_of, tiny_dataset, tiny_diffusion_backbone
    from lerobot_prefpi.policy.configuration_prefpi import PrefPIConfig
    from lerobot_prefpi.steering.train import check_dataset_features

    ds = tiny_dataset(tmp_path / "ds")
    inp, out = features_of(ds)
    cfg = PrefPIConfig(backbone=tiny_diffusion_backbone(), input_features=inp, output_features=out)
    check_dataset_features(cfg, ds.meta.features, tmp_path / "ds")  # matching: fine
    feats = {k: v for k, v in ds.meta.features.items() if k != "observation.environment_state"}
    with pytest.raises(ValueError, match=r"has no feature 'observation.environment_state'"):
        check_dataset_features(cfg, feats, tmp_path / "ds")
    wrong = {**ds.meta.features, "action": {**ds.meta.features["action"], "shape": (7,)}}
    with pytest.raises(ValueError, match=r"feature 'action' has shape \(7,\), the policy expects \(2,\)"):
        check_dataset_features(cfg, wrong, tmp_path / "ds")
