"""Demonstration files, pretraining, the DQN initialised from it, a short DQN run, the CLI,
teleoperation through a key source, deployment in the Diagram, simulation failures."""

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

from drake_tacto.cli import main
from drake_tacto.envs.extract import OBS_SIZE, unwrap_task
from drake_tacto.learning.extract_demos import (
    FORMAT,
    DemoError,
    Demonstration,
    load_demo,
    save_demo,
    scripted_demo,
    teleoperate,
)
from drake_tacto.learning.extract_motion import ACTIONS
from drake_tacto.learning.extract_pretrain import (
    PretrainConfig,
    PretrainNet,
    center_logits,
    fold_standardization,
    init_q_network,
    load_pretrained,
    make_dqn,
    peg_weights,
    pretrain,
    save_pretrained,
)
from drake_tacto.learning.extract_train import (
    EpisodeTracker,
    ExperimentProfile,
    make_train_env,
    pretraining_pegs,
    read_results,
    run_experiment,
)

warnings.filterwarnings("ignore", category=DeprecationWarning)


def synthetic_demo(T: int = 12, seed: int = 0, peg: str = "vertical") -> Demonstration:
    """A demonstration whose action is a function of the observation (learnable)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(T, OBS_SIZE))
    actions = [ACTIONS[int(i)] for i in np.where(obs[:, 0] > 0, 2, 1)]
    return Demonstration(peg=peg, orientation_deg=0.0, source="scripted", seed=seed,
                         success=True, actions=actions, t_s=np.arange(T) * 0.1,
                         p_WE_m=rng.normal(size=(T, 3)), quat_WE=np.tile([1.0, 0, 0, 0], (T, 1)),
                         pressure=obs[:, 5:7], delta_q=obs[:, 7:15].reshape(T, 2, 4),
                         observation=obs)


def test_demo_round_trip_is_exact_and_pickle_free(tmp_path):
    demo = synthetic_demo()
    path = save_demo(demo, tmp_path / "d.npz")
    with np.load(path, allow_pickle=False) as z:
        assert str(z["format"]) == FORMAT and z["keys"][0].startswith("Key")
    back = load_demo(path)
    assert back.actions == demo.actions
    np.testing.assert_array_equal(back.observation, demo.observation)
    np.testing.assert_array_equal(back.delta_q, demo.delta_q)
    assert not list(tmp_path.glob(".*tmp"))  # written through a temporary file


def _write_raw(path, **changes):
    demo = synthetic_demo()
    save_demo(demo, path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        del arrays[k]
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("changes, key, text", [
    ({"actions": np.array(["z+"] * 11 + ["jump"])}, "actions", "unknown action"),
    ({"observation": np.zeros((12, 14))}, "observation", "shape"),
    ({"delta_q": np.zeros((12, 2, 3))}, "delta_q", "shape"),
    ({"actions": np.array([], dtype=str)}, "actions", "no steps"),
    ({"pressure": None}, "pressure", "missing"),
    ({"pressure": np.full((12, 2), np.nan)}, "pressure", "finite"),
    ({"format": np.array("something/else")}, "format", "expected"),
    ({"orientation_deg": np.array("abc")}, "orientation_deg", "a number"),
    ({"seed": np.array(1.5)}, "seed", "an integer"),
    ({"source": np.array("dream")}, "source", "not one of"),
    ({"action_names": np.array(["a", "b"])}, "action_names", "vocabulary"),
    ({"keys": None}, "keys", "missing"),
    ({"keys": np.array(["x"] * 12)}, "keys", "key code"),
])
def test_bad_demonstration_files_give_clear_errors(tmp_path, changes, key, text):
    path = _write_raw(tmp_path / "bad.npz", **changes)
    with pytest.raises(DemoError) as err:
        load_demo(path)
    assert str(path) in str(err.value) and f"'{key}'" in str(err.value) and text in str(err.value)


def test_truncated_demonstration_file_is_named(tmp_path):
    path = save_demo(synthetic_demo(), tmp_path / "d.npz")
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(DemoError, match=r"d\.npz: not a readable npz archive"):
        load_demo(path)


def test_object_arrays_are_refused_without_unpickling(tmp_path):
    path = tmp_path / "pickled.npz"
    arrays = {"format": np.array(FORMAT), "actions": np.array([{"a": 1}], dtype=object)}
    np.savez(path, **arrays)
    with pytest.raises(DemoError, match="not a readable npz|'actions'"):
        load_demo(path)
    with pytest.raises(DemoError, match="not found"):
        load_demo(tmp_path / "missing.npz")


def test_pretraining_lowers_its_loss_and_round_trips(tmp_path):
    demos = [synthetic_demo(seed=s) for s in range(4)]
    result = pretrain(demos, PretrainConfig(epochs=150, seed=0))
    assert result.losses[-1] < 0.6 * result.losses[0]
    assert result.accuracy > 0.8
    path = save_pretrained(result, tmp_path / "net")
    net = load_pretrained(path)
    x = torch.from_numpy(demos[0].observation.astype(np.float32))
    torch.testing.assert_close(net(x), result.net(x), rtol=0, atol=0)
    torch.testing.assert_close(net.proba(x).sum(dim=1), torch.ones(len(x)))
    with pytest.raises(ValueError, match="at least one"):
        pretrain([])
    # A sidecar of another architecture, a broken one, a missing one: errors name the file.
    sidecar = path.with_suffix(".json")
    meta = json.loads(sidecar.read_text())
    sidecar.write_text(json.dumps({**meta, "net_arch": [8, 4]}))
    with pytest.raises(ValueError, match=r"net\.safetensors: weights do not fit .*\[8, 4\]"):
        load_pretrained(path)
    sidecar.write_text(json.dumps({**meta, "weights_sha256": "0" * 64}))  # another save's
    with pytest.raises(ValueError, match=r"net\.safetensors: its bytes do not match the digest"):
        load_pretrained(path)
    sidecar.write_text("{")
    with pytest.raises(ValueError, match=r"net\.json: not valid JSON"):
        load_pretrained(path)
    sidecar.unlink()
    with pytest.raises(FileNotFoundError, match=r"net\.json not found"):
        load_pretrained(path)


class _SpacesOnly(gym.Env):
    """The extraction env's spaces without the simulation (for network-shape tests)."""

    observation_space = gym.spaces.Box(-20, 20, (OBS_SIZE,), np.float32)
    action_space = gym.spaces.Discrete(len(ACTIONS))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(OBS_SIZE, np.float32), {}

    def step(self, action):
        return np.zeros(OBS_SIZE, np.float32), 0.0, True, False, {}


def _pressure_demos(seeds, rng):
    """Demonstrations whose action follows a pad's pressure (std 0.01, as in the env) next to
    features of std 1 that carry nothing."""
    demos = []
    for s in seeds:
        d = synthetic_demo(T=40, seed=s)
        d.observation[:, 5] = 0.09 + 0.01 * rng.normal(size=40)
        d.actions = [ACTIONS[2] if p > 0.09 else ACTIONS[5] for p in d.observation[:, 5]]
        demos.append(d)
    return demos


def test_pretraining_standardises_the_tactile_features_into_the_first_layer():
    """Raw, the network memorises the noise and misses the pressure on new demonstrations;
    standardised it learns the pressure; folded, it reads the raw observation exactly as the
    standardised one did, and its logits are centred."""
    rng = np.random.default_rng(0)
    demos, held_out = _pressure_demos(range(4), rng), _pressure_demos(range(10, 14), rng)
    Xh = torch.from_numpy(np.concatenate([d.observation for d in held_out]).astype(np.float32))
    yh = torch.from_numpy(np.concatenate([d.action_indices() for d in held_out]))
    nets = {s: pretrain(demos, PretrainConfig(epochs=100, seed=0, standardize=s)).net
            for s in (False, True)}
    with torch.no_grad():
        acc = {s: float((n(Xh).argmax(dim=1) == yh).float().mean()) for s, n in nets.items()}
    assert acc[False] < 0.6 and acc[True] > 0.9, acc
    std = nets[True]
    X = torch.from_numpy(np.concatenate([d.observation for d in demos]).astype(np.float32))
    with torch.no_grad():  # centred: the DQN starts from Q-values of the rewards' scale
        assert float(std(X).max(dim=1).values.mean()) == pytest.approx(0.0, abs=1e-5)
    mu, sd = X.mean(0), torch.clamp(X.std(0, unbiased=False), min=0.005)
    net = PretrainNet()
    before = net((X - mu) / sd)
    fold_standardization(net, mu.numpy(), sd.numpy())
    torch.testing.assert_close(net(X), before, rtol=1e-4, atol=1e-4)


def test_centring_the_logits_keeps_the_probabilities():
    X = np.random.default_rng(1).normal(size=(50, OBS_SIZE)).astype(np.float32)
    net = PretrainNet()
    with torch.no_grad():
        before = net.proba(torch.from_numpy(X))
        center_logits(net, X)
        torch.testing.assert_close(net.proba(torch.from_numpy(X)), before)
        assert float(net(torch.from_numpy(X)).max(dim=1).values.mean()) == pytest.approx(
            0.0, abs=1e-5)


def test_every_peg_weighs_the_same_in_pretraining():
    demos = [synthetic_demo(T=13, peg="vertical")] + [
        synthetic_demo(T=30, seed=s, peg="curved") for s in range(4)]
    w = peg_weights(demos)
    assert w[:13].sum() == pytest.approx(w[13:].sum()) and w.mean() == pytest.approx(1.0)


def test_q_network_after_initialisation_equals_the_pretrained_network():
    net = pretrain([synthetic_demo(seed=s) for s in range(2)], PretrainConfig(epochs=5)).net
    model = make_dqn(_SpacesOnly(), pretrained=net, total_timesteps=1000, seed=0)
    x = torch.randn(64, OBS_SIZE, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        q, q_target, logits = model.policy.q_net(x), model.policy.q_net_target(x), net(x)
    torch.testing.assert_close(q, logits, rtol=0, atol=0)
    torch.testing.assert_close(q_target, logits, rtol=0, atol=0)
    assert torch.equal(q.argmax(1), net.proba(x).argmax(1))
    actions, _ = model.predict(x.numpy(), deterministic=True)
    np.testing.assert_array_equal(actions, logits.argmax(1).numpy())
    # The thesis' exploration: 200 steps from scratch, 50 when pretrained.
    assert model.exploration_fraction * 1000 == pytest.approx(50)
    scratch = make_dqn(_SpacesOnly(), pretrained=None, total_timesteps=1000, seed=0)
    assert scratch.exploration_fraction * 1000 == pytest.approx(200)
    assert (scratch.batch_size, scratch.train_freq.frequency, scratch.target_update_interval,
            scratch.gamma) == (32, 4, 8, 0.75)
    # Adam 1e-4 in every condition (at 1e-3 the first updates erased the pretrained pulls).
    assert scratch.learning_rate == model.learning_rate == 1e-4
    init_q_network(scratch, net)
    with torch.no_grad():
        torch.testing.assert_close(scratch.policy.q_net(x), logits, rtol=0, atol=0)
    assert pretraining_pegs("slanted", "other_two") == ["vertical", "curved"]


def test_scripted_demo_pretrain_dqn_end_to_end_with_a_failure_and_deployment(tmp_path):
    """Record one demonstration, pretrain, train a DQN over a simulation failure, deploy."""
    from drake_tacto.learning.extract_deploy import build_deployed, run_deployed

    torch.set_num_threads(1)
    demo = scripted_demo("vertical", 0.0, seed=1)
    assert demo.success and demo.n_steps < 32
    net = pretrain([demo], PretrainConfig(epochs=60, seed=0)).net
    env = make_train_env("vertical")
    task = unwrap_task(env)
    original, calls = task.advance, {"n": 0}

    def flaky_advance(*args):
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("simulated solver failure")
        return original(*args)

    task.advance = flaky_advance
    model = make_dqn(env, pretrained=net, total_timesteps=60, seed=0,
                     tensorboard_log=str(tmp_path / "tb"))
    tracker = EpisodeTracker(total_timesteps=60, progress=False)
    model.learn(total_timesteps=60, callback=tracker)
    assert model.num_timesteps == 60 and tracker.failures == 1  # truncated, training went on
    assert tracker.episodes >= 2 and list((tmp_path / "tb").iterdir())
    model.save(tmp_path / "dqn.zip")

    simulator, h = build_deployed(model, "vertical", seed=1)
    obs, _ = make_train_env("vertical").reset(seed=1)
    controller_obs = h["controller"].GetOutputPort("observation").Eval(
        h["controller"].GetMyContextFromRoot(simulator.get_context()))
    np.testing.assert_allclose(controller_obs, obs, atol=1e-5)
    outcome = run_deployed(simulator, h, max_steps=3)
    action = h["policy"].GetOutputPort("action").Eval(
        h["policy"].GetMyContextFromRoot(simulator.get_context()))
    assert 0 <= int(action[0]) < len(ACTIONS) and outcome["steps"] == 3


def test_cli_pretrain_and_a_bad_file(tmp_path, capsys):
    demos = tmp_path / "demos"
    for s in range(2):
        save_demo(synthetic_demo(seed=s), demos / f"v_{s}.npz")
    out = tmp_path / "net"
    assert main(["extract", "pretrain", "--demos", str(demos), "--epochs", "5",
                 "--out", str(out)]) == 0
    assert out.with_suffix(".safetensors").is_file() and out.with_suffix(".json").is_file()
    _write_raw(demos / "v_bad.npz", actions=np.array(["z+"] * 11 + ["fly"]))
    assert main(["extract", "pretrain", "--demos", str(demos), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "v_bad.npz" in err and "'actions'" in err and "fly" in err


class _ScriptedKeys:
    """Key presses as the browser would deliver them, poll by poll."""

    def __init__(self, polls):
        self.polls = list(polls)

    def poll(self):
        return self.polls.pop(0) if self.polls else ["stop"]


def test_teleoperation_records_each_key_press(tmp_path):
    path = teleoperate("vertical", 0.0, tmp_path / "teleop.npz", seed=0,
                       keys=_ScriptedKeys([["z+"], [], ["z+", "x+"], ["stop"]]),
                       sleep=lambda s: None)
    demo = load_demo(path)
    assert demo.source == "teleop" and demo.actions == ["z+", "z+", "x+"]
    assert demo.t_s[1] > demo.t_s[0] and demo.p_WE_m[1, 2] > demo.p_WE_m[0, 2]


def test_training_writes_checkpoints_and_resumes(tmp_path, monkeypatch):
    from drake_tacto.envs.extract import PegExtractionTask
    from drake_tacto.learning.extract_train import train

    episodes: list[tuple[int, tuple[float, float]]] = []  # each reset's sensor seed and error
    original_reset = PegExtractionTask.reset

    def recording_reset(self, simulator, context, np_random):
        original_reset(self, simulator, context, np_random)
        episodes.append((self.sensor_seed, self.grasp_error_m))

    monkeypatch.setattr(PegExtractionTask, "reset", recording_reset)
    torch.set_num_threads(1)
    model, tracker = train("vertical", pretrained=None, total_timesteps=24, seed=0,
                           out_dir=tmp_path, checkpoint_every=12, progress=False)
    assert (tmp_path / "checkpoints" / "dqn_24_steps.zip").is_file()
    assert (tmp_path / "checkpoints" / "dqn_replay_buffer_24_steps.npz").is_file()
    assert (tmp_path / "dqn_final.zip").is_file() and list((tmp_path / "tb").iterdir())
    from drake_tacto.learning.extract_train import load_dqn

    back = load_dqn(tmp_path / "dqn_final.zip")  # no env: the spaces come from the task
    obs = model.observation_space.sample()
    np.testing.assert_allclose(back.q_net(back.q_net.obs_to_tensor(obs)[0]).detach().numpy(),
                               model.q_net(model.q_net.obs_to_tensor(obs)[0]).detach().numpy())
    first_run = list(episodes)
    episodes.clear()
    resumed, _ = train("vertical", pretrained=None, total_timesteps=36, seed=0,
                       out_dir=tmp_path, resume=True, checkpoint_every=12, progress=False)
    assert resumed.num_timesteps == 36 and resumed.replay_buffer.size() > 24  # buffer kept
    # The resumed run draws new episodes; it does not replay the first run's.
    assert episodes and not set(episodes) & set(first_run)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train("vertical", pretrained=None, total_timesteps=4, seed=0,
              out_dir=tmp_path / "empty", resume=True, progress=False)
    # A model file without its buffer is never resumed from: the newest complete pair is.
    from drake_tacto.learning.extract_train import latest_complete_checkpoint

    ckpts = tmp_path / "checkpoints"
    (ckpts / "dqn_replay_buffer_36_steps.npz").unlink()
    assert latest_complete_checkpoint(ckpts).name == "dqn_24_steps.zip"
    for buffer in ckpts.glob("dqn_replay_buffer_*.npz"):
        buffer.unlink()
    with pytest.raises(FileNotFoundError, match="replay buffer"):
        latest_complete_checkpoint(ckpts)
    # A fresh run into the folder keeps the earlier checkpoints, out of a resume's way.
    train("vertical", pretrained=None, total_timesteps=4, seed=0, out_dir=tmp_path,
          checkpoint_every=4, progress=False)
    assert (tmp_path / "replaced-0" / "checkpoints" / "dqn_36_steps.zip").is_file()
    assert sorted(p.name for p in ckpts.glob("*.zip")) == ["dqn_4_steps.zip"]


def test_results_table_goes_to_the_benchmarks_extract_section(tmp_path):
    import json

    rows = [{"peg": p, "condition": c, "seed": s, "episodes_to_success": e,
             "censored": e == 60, "episodes": e, "steps": 8 * e, "wall_s": 1.0}
            for p, c, s, e in (("vertical", "none", 0, 60), ("vertical", "all", 0, 6),
                               ("slanted", "none", 0, 30), ("slanted", "all", 0, 9))]
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    bench = tmp_path / "BENCHMARKS.md"
    bench.write_text("# Benchmarks\n\n<!-- sim:begin -->\nkept\n<!-- sim:end -->\n")
    args = ["extract", "evaluate", "--results", str(run_dir), "--benchmarks", str(bench)]
    assert main(args) == 0
    assert main(args) == 0  # a rerun replaces the section
    text = bench.read_text()
    assert text.count("<!-- extract:begin -->") == 1 and "kept" in text
    assert "| vertical | 60.0 (n=1, 1 censored) | 6.0 (n=1) |" in text
    assert "ratio 6.00x" in text
    assert "all 45.0/7.5 = 6.00x (n=2)" in text


def test_profile_grid_runs_seed_by_seed_and_honours_condition_seeds():
    from drake_tacto.learning.extract_train import PROFILES, ExperimentProfile

    p = ExperimentProfile(pegs=("vertical", "curved"), conditions=("none", "other"),
                          seeds=(0, 1), condition_seeds={"other": (0,)})
    assert p.grid() == [("vertical", "none", 0), ("vertical", "other", 0),
                        ("curved", "none", 0), ("curved", "other", 0),
                        ("vertical", "none", 1), ("curved", "none", 1)]
    assert len(PROFILES["compact"].grid()) == 3 * 5 * 3


def test_a_grid_resumes_only_with_its_own_settings_and_survives_a_cut_line(tmp_path):
    demos = [save_demo(synthetic_demo(seed=s), tmp_path / f"v_{s}.npz") for s in range(2)]
    profile = ExperimentProfile(pegs=("vertical",), conditions=("none",), seeds=(0,),
                                max_episodes=1)
    out = tmp_path / "grid"
    out.mkdir()
    done = {"peg": "vertical", "condition": "none", "seed": 0, "episodes_to_success": 1}
    # A finished run, then a row cut short by a crash in the middle of its write.
    (out / "results.jsonl").write_text(json.dumps(done) + "\n" + '{"peg": "vert')
    with pytest.warns(UserWarning, match="line 2 is cut short"):
        rows = run_experiment(profile, demos, out, progress=False)  # nothing left to run
    assert rows == [done]
    assert (out / "results.jsonl").read_text() == json.dumps(done) + "\n"
    assert json.loads((out / "grid.json").read_text())["n_demos"] == 2
    other = ExperimentProfile(pegs=("vertical",), conditions=("none",), seeds=(0,),
                              max_episodes=5)
    with pytest.raises(ValueError, match=r"grid\.json: key 'profile' differs"):
        run_experiment(other, demos, out, progress=False)
    with pytest.raises(ValueError, match=r"grid\.json: key 'demos_sha256' differs"):
        run_experiment(profile, demos[:1] + [save_demo(synthetic_demo(seed=5), tmp_path / "v_1.npz")],
                       out, progress=False)
    (out / "results.jsonl").write_text(json.dumps(done) + "\n{broken\n" + json.dumps(done) + "\n")
    with pytest.raises(ValueError, match=r"results\.jsonl: line 2 is not valid JSON"):
        read_results(out / "results.jsonl")
