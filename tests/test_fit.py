"""Tiers (c)–(f) for fit: the policy file, determinism, bad data, learning, the CLI."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from nopg_cli.demos import load_demos, save_demos
from nopg_cli.errors import NopgError
from nopg_cli.evaluate import policy_actions, rollout
from nopg_cli.fit import FitConfig, run_fit
from nopg_cli.policy import FORMAT_VERSION, load_policy, save_policy
from nopg_cli.record.headless import in_memory
from nopg_cli.tasks import get_task


def grid_demos(tmp_path, shape=(10, 10, 2)):
    task = get_task("pendulum")
    return in_memory(task, "grid", 0, 0.0, shape=shape), task


def quick_fit(tmp_path, variant="d", iterations=15, seed=0):
    demos, task = grid_demos(tmp_path)
    cfg = FitConfig(variant=variant, iterations=iterations, seed=seed)
    return run_fit(demos, task, cfg, progress=False)


@pytest.mark.parametrize("variant", ["d", "s"])
def test_save_load_gives_identical_actions(tmp_path, variant):
    pf, state = quick_fit(tmp_path, variant)
    assert state.stop_reason is None and len(state.history) == 15
    path = save_policy(tmp_path / "p.pt", pf)
    loaded = load_policy(path)
    obs = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (64, 3)))
    with torch.no_grad():
        torch.testing.assert_close(loaded.net.mean_std(obs), pf.net.mean_std(obs), rtol=0, atol=0)
    assert loaded.metadata.variant == variant and loaded.metadata.k >= 1
    for key in ("support_states", "q", "mu", "h_s", "h_a"):
        torch.testing.assert_close(loaded.model[key], pf.model[key])
    # Actions stay inside the bounds whatever the input.
    with torch.no_grad():
        far = loaded.net(obs * 1e3)
    assert float(far.abs().max()) <= 2.0


def test_same_seed_same_policy_and_other_seed_differs(tmp_path):
    a, _ = quick_fit(tmp_path, "s", seed=1)
    b, _ = quick_fit(tmp_path, "s", seed=1)
    c, _ = quick_fit(tmp_path, "s", seed=2)
    for (k, va), vb in zip(a.net.state_dict().items(), b.net.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    assert [h["j_hat"] for h in a.metadata.history] == [h["j_hat"] for h in b.metadata.history]
    assert not torch.equal(a.net.mean_head.weight, c.net.mean_head.weight)


def test_fit_improves_the_model_return(tmp_path):
    pf, state = quick_fit(tmp_path, "d", iterations=40)
    j = [h["j_hat"] for h in state.history]
    assert j[-1] > j[0]


def test_interrupt_keeps_the_policy_so_far(tmp_path, monkeypatch):
    import nopg_cli.fit as fit_mod

    calls = {"n": 0}
    real = fit_mod.evaluate

    def flaky(*args, **kwargs):
        # Count the updates' evaluations only (the ones with a gradient): the start's choice
        # and the k* pass come first and evaluate without one.
        if torch.is_grad_enabled():
            calls["n"] += 1
            if calls["n"] == 5:
                raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(fit_mod, "evaluate", flaky)
    demos, task = grid_demos(tmp_path)
    pf, state = run_fit(demos, task, FitConfig(iterations=50), progress=False)
    assert state.stop_reason == "interrupted"
    assert len(state.history) == 4  # updates 0..3 ran; the 5th evaluation was interrupted
    assert pf.metadata.stop_reason == "interrupted"


def test_nan_stops_with_last_good_policy(tmp_path, monkeypatch):
    import nopg_cli.fit as fit_mod

    real = fit_mod.evaluate
    calls = {"n": 0}

    def poisoned(model, variant, act_next, act_mu0, k, solver=None, **kw):
        calls["n"] += torch.is_grad_enabled()  # the updates' evaluations, as above
        if calls["n"] == 4 and torch.is_grad_enabled():
            act_next = act_next * float("nan")
        return real(model, variant, act_next, act_mu0, k, solver, **kw)

    monkeypatch.setattr(fit_mod, "evaluate", poisoned)
    demos, task = grid_demos(tmp_path)
    pf, state = run_fit(demos, task, FitConfig(iterations=20), progress=False)
    assert state.stop_reason and "non-finite" in state.stop_reason
    assert all(torch.isfinite(p).all() for p in pf.net.parameters())
    assert np.isfinite(pf.metadata.j_hat)


def test_degenerate_data_errors_or_falls_back(tmp_path, make_demos):
    task = get_task("mountaincar")
    one = make_demos((1,))
    with pytest.raises(NopgError, match="at least 2 transitions"):
        run_fit(one, task, FitConfig(iterations=1), progress=False)
    # All states equal and a constant action: documented bandwidth fallback, no NaN.
    d = make_demos((6, 6))
    same = type(d)(
        **{
            **d.arrays(),
            "observations": np.zeros_like(d.observations),
            "next_observations": np.zeros_like(d.observations),
            "actions": np.ones_like(d.actions),
        },
        metadata=d.metadata,
    )
    pf, state = run_fit(same, task, FitConfig(iterations=3), progress=False)
    assert np.isfinite(pf.metadata.j_hat) and state.stop_reason is None
    assert pf.metadata.h_s == [1.0, 1.0]


def test_policy_stays_within_the_demonstrated_actions(tmp_path):
    """Pendulum bounds are ±2, the data only shows [−1, 0.5]: the policy may not leave it."""
    demos, task = grid_demos(tmp_path)
    narrow = type(demos)(
        **{**demos.arrays(), "actions": np.clip(demos.actions, -1.0, 0.5)},
        metadata=demos.metadata,
    )
    # Without mirror images: the images of [−1, 0.5] would show [−0.5, 1] too.
    cfg = FitConfig(iterations=30, lr=0.1, mirror=False)
    pf, _ = run_fit(narrow, task, cfg, progress=False)
    assert pf.metadata.action_low == [-1.0] and pf.metadata.action_high == [0.5]
    obs = torch.as_tensor(np.random.default_rng(0).uniform(-8, 8, size=(2000, 3)))
    with torch.no_grad():
        acts = pf.net(obs)
    assert float(acts.min()) >= -1.0 and float(acts.max()) <= 0.5
    assert float(acts.max() - acts.min()) > 0.5  # it does use the range


def test_bad_config_is_refused():
    with pytest.raises(NopgError):
        FitConfig(variant="x")
    with pytest.raises(NopgError):
        FitConfig(gamma=1.0)
    with pytest.raises(NopgError):
        FitConfig(action_factor=(0.0,))


def test_policy_file_is_safe_and_versioned(tmp_path):
    pf, _ = quick_fit(tmp_path, iterations=2)
    path = save_policy(tmp_path / "p.pt", pf)
    with pytest.raises(NopgError, match="already exists"):
        save_policy(path, pf)
    blob = torch.load(path, weights_only=True)
    meta = json.loads(blob["metadata"])
    for key in (
        "task",
        "variant",
        "h_s",
        "h_a",
        "k",
        "data_fingerprint",
        "history",
        "package_version",
        "config",
    ):
        assert key in meta
    blob["format_version"] = torch.tensor(FORMAT_VERSION + 1)
    torch.save(blob, tmp_path / "future.pt")
    with pytest.raises(NopgError, match="format version"):
        load_policy(tmp_path / "future.pt")

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    torch.save(
        {"format_version": torch.tensor(1), "metadata": "{}", "x": Evil()}, tmp_path / "evil.pt"
    )
    with pytest.raises(NopgError, match="not a safe policy file"):
        load_policy(tmp_path / "evil.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a policy")
    with pytest.raises(NopgError, match="not a readable policy file"):
        load_policy(tmp_path / "junk.pt")


def test_cli_fit_end_to_end(tmp_path, cli):
    demo = tmp_path / "mc.npz"
    r = cli(
        "record",
        "mountaincar",
        "--source",
        "script",
        "--episodes",
        "2",
        "--seed",
        "0",
        "--out",
        demo,
    )
    assert r.exit_code == 0, r.output
    out = tmp_path / "mc.pt"
    r = cli("fit", demo, "--iterations", "5", "--out", out, "--quiet")
    assert r.exit_code == 0, r.output
    assert "J_hat" in r.output and out.exists()
    pf = load_policy(out)
    assert pf.metadata.task == "mountaincar"
    assert pf.metadata.n == load_demos(demo).n
    before = out.read_bytes()
    r = cli("fit", demo, "--iterations", "5", "--out", out, "--quiet")
    assert r.exit_code == 2 and "already exists" in r.stderr
    assert out.read_bytes() == before
    r = cli(
        "fit",
        demo,
        "--iterations",
        "1",
        "--out",
        out,
        "--quiet",
        "--force",
        "--action-factor",
        "1,2",
    )
    assert r.exit_code == 2 and "needs 1 value, got 2" in r.stderr
    r = cli("fit", demo, "--iterations", "2", "--out", out, "--quiet", "--force", "--precision",
            "float32")  # fmt: skip
    assert r.exit_code == 0, r.output
    assert load_policy(out).metadata.kernel_dtype == "float32"


def test_float32_iterative_fit_tracks_float64_exact(tmp_path):
    """The large-n path (float32 kernels, iterative solve to 1e-4) chosen on small data gives
    the same Ĵ trajectory as the exact float64 one, to the solver's tolerance."""
    demos, task = grid_demos(tmp_path)
    cfg = FitConfig(iterations=20, precision="float64", solver="direct")
    exact = run_fit(demos, task, cfg, progress=False)
    cfg = FitConfig(iterations=20, precision="float32", solver="krylov")
    fast = run_fit(demos, task, cfg, progress=False)
    assert fast[0].metadata.kernel_dtype == "float32"
    assert exact[0].metadata.solver["updates_by"] == {"direct": 20}
    assert fast[0].metadata.solver["updates_by"] == {"krylov": 20}
    j_exact = np.array([h["j_hat"] for h in exact[1].history])
    j_fast = np.array([h["j_hat"] for h in fast[1].history])
    np.testing.assert_allclose(j_fast, j_exact, rtol=2e-3)
    assert exact[0].metadata.k == fast[0].metadata.k


def test_cli_fit_warns_when_data_cannot_rank_policies(tmp_path, cli):
    """Random mountaincar driving that never reaches the flag: reward −1 everywhere and no
    terminal state, so Ĵ is the same for every policy; fit says so and still saves."""
    demo, out = tmp_path / "lost.npz", tmp_path / "lost.pt"
    r = cli("record", "mountaincar", "--source", "random", "--samples", "200", "--out", demo)
    assert r.exit_code == 0, r.output
    assert not load_demos(demo).terminated.any()
    r = cli("fit", demo, "--iterations", "2", "--out", out, "--quiet")
    assert r.exit_code == 0, r.output
    assert f"warning: {demo}: every transition has reward -1" in r.stderr
    assert "nothing to learn" in r.stderr
    assert load_policy(out).metadata.warnings
    # Data that reach the flag can rank policies: no warning.
    good, out2 = tmp_path / "mc.npz", tmp_path / "mc.pt"
    # Seeded: one scripted episode in five misses the flag, so a fresh seed failed 1 run in 25.
    r = cli("record", "mountaincar", "--source", "script", "--episodes", "2", "--seed", "0",
            "--out", good)  # fmt: skip
    assert r.exit_code == 0, r.output
    assert load_demos(good).terminated.any()
    r = cli("fit", good, "--iterations", "2", "--out", out2, "--quiet")
    assert r.exit_code == 0 and "nothing to learn" not in r.stderr
    assert not any("nothing to learn" in w for w in load_policy(out2).metadata.warnings)


def test_a_one_step_fit_can_be_evaluated_and_exported(tmp_path, cli):
    """--gamma 0 is in fit's range, so the policy it writes must load everywhere."""
    demo, out = tmp_path / "d.npz", tmp_path / "p.pt"
    r = cli("record", "mountaincar", "--source", "random", "--samples", "200", "--out", demo)
    assert r.exit_code == 0, r.stderr
    r = cli("fit", demo, "--gamma", "0", "--iterations", "2", "--out", out, "--quiet")
    assert r.exit_code == 0, r.stderr
    assert load_policy(out).metadata.gamma == 0.0
    r = cli("eval", out, "--episodes", "1", "--horizon", "10")
    assert r.exit_code == 0 and "γ=0)" in r.stdout, r.output
    r = cli("export", out, "--out", tmp_path / "p.ts.pt")
    assert r.exit_code == 0, r.output


def test_cli_fit_refuses_mixed_tasks(tmp_path, cli):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    assert (
        cli("record", "mountaincar", "--source", "script", "--episodes", "1", "--out", a).exit_code
        == 0
    )
    assert (
        cli("record", "pendulum", "--source", "grid", "--grid", "3x3x2", "--out", b).exit_code == 0
    )
    r = cli("fit", a, b, "--out", tmp_path / "p.pt", "--quiet")
    assert r.exit_code == 2 and "differs" in r.stderr and len(r.stderr.splitlines()) == 1


@pytest.mark.slow
def test_pendulum_grid_learns_to_swing_up(tmp_path):
    """Thesis §5.2 with every default: the 20×20×2 grid reaches ≥ −600 from the bottom."""
    demos, task = grid_demos(tmp_path, (20, 20, 2))
    pf, state = run_fit(demos, task, FitConfig(), progress=False)
    episode = rollout(task, policy_actions(pf.net), 1, seed=0)[0]
    assert episode.length == 500
    assert episode.ret >= -600, episode.ret


def test_every_update_is_kept(tmp_path):
    demos, task = grid_demos(tmp_path)
    untrained, _ = run_fit(demos, task, FitConfig(iterations=0), progress=False)
    one, state = run_fit(demos, task, FitConfig(iterations=1), progress=False)
    assert len(state.history) == 1
    assert not torch.equal(one.net.mean_head.weight, untrained.net.mean_head.weight)


def test_fit_refuses_wrong_observation_width(tmp_path, make_demos):
    d = make_demos((5,))  # 2-D states labelled as mountaincar are fine ...
    task = get_task("pendulum")  # ... but pendulum observations are 3-D
    meta = dict(d.metadata, task="pendulum")
    wrong = type(d)(**d.arrays(), metadata=meta)
    with pytest.raises(NopgError, match="observations have 2 dimensions"):
        run_fit(wrong, task, FitConfig(iterations=1), progress=False)


def test_policy_file_missing_model_is_refused(tmp_path):
    pf, _ = quick_fit(tmp_path, iterations=1)
    path = save_policy(tmp_path / "p.pt", pf)
    blob = torch.load(path, weights_only=True)
    del blob["model.q"]
    torch.save(blob, tmp_path / "noq.pt")
    with pytest.raises(NopgError, match="missing model.q"):
        load_policy(tmp_path / "noq.pt")


@pytest.mark.parametrize(
    ("env", "expected"),
    [({}, "10000"), ({"GOMP_SPINCOUNT": "5"}, "5"), ({"OMP_WAIT_POLICY": "ACTIVE"}, None)],
)
def test_package_shortens_openmp_spinning_unless_the_user_chose(env, expected):
    """Importing nopg_cli (before torch) caps libgomp's busy-wait, and keeps a user's choice."""
    import subprocess
    import sys
    from pathlib import Path

    code = "import os, nopg_cli; print(os.environ.get('GOMP_SPINCOUNT'))"
    drop = ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")
    base = {k: v for k, v in os.environ.items() if k not in drop}
    base["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    out = subprocess.run(
        [sys.executable, "-c", code], env={**base, **env}, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(expected)


def test_zero_pessimism_fit_ignores_the_support_measure(tmp_path):
    """β = 0 is Eq. 34's model: whatever the support kernel, the fit is the same bit for bit
    (and starts from the random policy, as before the pessimistic model existed)."""
    demos, task = grid_demos(tmp_path)
    runs = [
        run_fit(
            demos, task, FitConfig(iterations=5, pessimism=0.0, support_bandwidth=b), progress=False
        )
        for b in (None, (5.0,))
    ]
    (a, sa), (b, sb) = runs
    assert [h["j_hat"] for h in sa.history] == [h["j_hat"] for h in sb.history]
    assert torch.equal(a.net.mean_head.weight, b.net.mean_head.weight)
    assert a.metadata.selection["starts_tried"] == {}


def test_ascent_guard_restores_the_best_policy_and_halves_the_step(tmp_path):
    from dataclasses import replace as dc_replace

    from nopg_cli.fit import AscentGuard, prepare

    demos, task = grid_demos(tmp_path)
    prep = prepare(demos, task, FitConfig(), np.random.default_rng(0))
    prep = dc_replace(prep, support=dc_replace(prep.support, halt_value=-100.0, best_value=0.0))
    guard = AscentGuard(prep, lr=0.01)
    assert guard.tol == pytest.approx(2.0)  # 2 % of the span of returns, 100
    net = torch.nn.Linear(1, 1)

    class Up:
        lrs: list[float] = []

        def restart(self, lr):
            self.lrs.append(lr)

    up = Up()
    with torch.no_grad():
        net.weight.fill_(1.0)
    assert guard.accept(-50.0, net, up)  # the best so far
    with torch.no_grad():
        net.weight.fill_(2.0)
    assert guard.accept(-50.0 - 0.5 * guard.tol, net, up)  # a small dip: step on
    assert not guard.accept(-50.0 - 2 * guard.tol, net, up)  # a cliff: back to the best
    assert float(net.weight) == 1.0 and up.lrs == [0.005] and guard.backtracks == 1


def test_keyboard_actions_keep_a_bandwidth_that_interpolates_them(tmp_path, make_demos):
    """Arrow-key actions (−1, 0, +1 exactly): CV alone would collapse h_a to ~0.008."""
    from nopg_cli.fit import prepare

    task = get_task("mountaincar")
    d = make_demos((60, 60, 60))
    keys = np.random.default_rng(0).choice([-1.0, 0.0, 1.0], size=(d.n, 1))
    arrays = {**d.arrays(), "actions": keys}
    prep = prepare(
        type(d)(**arrays, metadata=d.metadata), task, FitConfig(), np.random.default_rng(0)
    )
    assert prep.h_a[0] >= 0.25 and float(prep.support.h[0]) >= 0.25


@pytest.mark.slow
def test_pessimistic_fit_does_not_stall_where_eq34_does():
    """Two scripted mountaincar demonstrations whose Eq. 34 policy stalls on the slope
    (benchmarks/trust.py, seed 3): the default pessimistic fit reaches the flag, and the
    stalled Eq. 34 policy is flagged by eval as overrated."""
    from benchmarks.common import record
    from nopg_cli.evaluate import build_eval_data

    task = get_task("mountaincar")
    demos = record(task, "script", 3, noise=task.noise_std, episodes=2)
    results = {}
    for beta in (1.0, 0.0):
        # Eq. 34 is the thesis' model with its exact gradient: the state-adjusted one (the
        # default) un-stalls this seed even without the pessimism.
        grad = None if beta else "exact"
        cfg = FitConfig(seed=3, pessimism=beta, gradient=grad)
        pf, _ = run_fit(demos, task, cfg, progress=False)
        results[beta] = build_eval_data(pf, task, episodes=10, seed=0)
    assert all(e.success for e in results[1.0].episodes)
    stalled = results[0.0]
    assert not any(e.success for e in stalled.episodes)
    assert stalled.summary.overrated_by is not None


def test_pessimistic_fit_reports_its_bandwidth_sensitivity(tmp_path, monkeypatch):
    """The fitted policy is re-rated with narrower and wider state kernels; the unchanged
    kernel reproduces the fit's own Ĵ, so the check compares like with like (exactly, with
    the exact solver; a Krylov-solved Ĵ agrees to its 1e-4 tolerance)."""
    import nopg_cli.fit as fit_mod

    demos, task = grid_demos(tmp_path)
    cfg = FitConfig(iterations=3, solver="direct")
    pf, _ = run_fit(demos, task, cfg, progress=False)
    alt = pf.metadata.support.j_hat_state_bandwidth
    assert set(alt) == {"0.7", "1.4"} and all(np.isfinite(list(alt.values())))
    assert len(set(alt.values())) == 2  # the kernel's reach does change Ĵ
    monkeypatch.setattr(fit_mod, "SENSITIVITY_FACTORS", (1.0,))
    again, _ = run_fit(demos, task, cfg, progress=False)
    assert again.metadata.support.j_hat_state_bandwidth["1"] == pytest.approx(
        again.metadata.j_hat, rel=1e-9
    )
    eq34, _ = run_fit(demos, task, FitConfig(iterations=3, pessimism=0.0), progress=False)
    assert eq34.metadata.support.j_hat_state_bandwidth is None


def test_our_adam_moves_weights_bit_for_bit_like_torchs():
    from nopg_cli.optim import Adam

    torch.manual_seed(0)
    a = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.Tanh(), torch.nn.Linear(5, 2)).double()
    b = copy.deepcopy(a)
    ours, theirs = Adam(a.parameters(), lr=0.01), torch.optim.Adam(b.parameters(), lr=0.01)
    x = torch.randn(7, 3, dtype=torch.float64)
    for step in range(60):
        if step == 30:  # AscentGuard halves the rate mid-fit
            ours.lr = theirs.param_groups[0]["lr"] = 0.005
        for net, opt in ((a, ours), (b, theirs)):
            opt.zero_grad()
            loss = (
                (net(x) ** 2).sum() if step % 7 else net[2](torch.tanh(x @ net[0].weight.T)).sum()
            )
            loss.backward()
            if step % 5 == 0:
                net[0].bias.grad = None  # a tensor without a gradient this step
            opt.step()
    for p, q in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(p, q)


def test_a_fit_never_imports_the_compiler_stack(tmp_path):
    """torch.optim's optimizers import torch._dynamo (seconds) on first use; a fit must not."""
    from tests.conftest import subprocess_env, synthetic_demos

    demo = save_demos(tmp_path / "d.npz", synthetic_demos())
    code = (
        "import sys\n"
        "from click.testing import CliRunner\n"
        "from nopg_cli.cli import main\n"
        f"r = CliRunner().invoke(main, ['fit', {str(demo)!r}, '--out', {str(tmp_path / 'p.pt')!r},"
        " '--iterations', '3', '--quiet'])\n"
        "assert r.exit_code == 0, r.output\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env=subprocess_env(), capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_restarts_keep_the_best_final_j_hat():
    from tests.conftest import synthetic_demos

    demos, task = synthetic_demos((8, 8, 8)), get_task("mountaincar")
    one, _ = run_fit(demos, task, FitConfig(seed=0, iterations=3), progress=False)
    three, _ = run_fit(demos, task, FitConfig(seed=0, iterations=3, restarts=3), progress=False)
    tried = three.metadata.selection["restart_j_hats"]
    assert len(tried) == 2
    assert three.metadata.j_hat == max([one.metadata.j_hat, *tried])


def test_fit_options_default_to_fit_config():
    """One source of defaults: every `nopg fit` option named after a FitConfig field
    defaults to that field's value, and its choices are the config's own."""
    from dataclasses import fields

    from nopg_cli.cli import fit as fit_cmd
    from nopg_cli.fit import GRADIENTS, INITS, PRECISIONS
    from nopg_cli.nopg.solve import SOLVERS

    config = {f.name: f.default for f in fields(FitConfig)}
    checked = []
    for param in fit_cmd.params:
        if param.name not in config:
            continue
        default = config[param.name]
        if isinstance(default, tuple) or default is None:
            assert param.default is None, param.name  # parsed from a string, or automatic
        else:
            assert param.default == default, (param.name, param.default, default)
        checked.append(param.name)
    assert {"iterations", "lr", "solver", "precision", "pessimism", "variant"} <= set(checked)
    choices = {p.name: tuple(p.type.choices) for p in fit_cmd.params if hasattr(p.type, "choices")}
    assert set(choices["solver"]) == set(SOLVERS) and set(choices["precision"]) == set(PRECISIONS)
    assert "init" not in choices or set(choices["init"]) == set(INITS)
    assert set(choices["gradient"]) == set(GRADIENTS)


def test_rival_fit_keeps_the_policy_the_pessimistic_model_rates_higher(tmp_path):
    demos, task = grid_demos(tmp_path)
    pf, _ = run_fit(demos, task, FitConfig(iterations=3, rival=True), progress=False)
    sel = pf.metadata.selection
    assert {"rival_j_hat", "own_j_hat"} <= set(sel)
    kept = sel["rival_j_hat"] if sel["chosen"] == "eq34" else sel["own_j_hat"]
    assert kept == max(sel["rival_j_hat"], sel["own_j_hat"]) == pf.metadata.j_hat


def test_late_failures_are_measured_against_the_discount_horizon():
    """Random cart-pole data fall after ≈ 260 steps, γ = 0.99 sees ≈ 100. Mountaincar's
    terminal states are successes: no failures at all."""
    from benchmarks.common import record
    from nopg_cli.fit import late_failures

    cart = get_task("cartpole")
    data = record(cart, "random", 0, samples=1000)
    late = late_failures(data, cart.gamma, cart)
    assert late is not None and late > 100
    assert late_failures(data, 0.999, cart) is None
    mc = get_task("mountaincar")
    assert late_failures(record(mc, "script", 0, episodes=2), mc.gamma, mc) is None


def test_fit_warns_when_its_model_rates_constant_actions_at_the_ceiling():
    """One-step transitions of random 500 Hz cart-pole data: the model rates even constant
    voltages at the 1/(1 − γ) ceiling, and fit says J_hat cannot rank policies (naming the
    late failures and --model-step). The task's 20-step transitions see the pole fall."""
    from benchmarks.common import record

    cart = get_task("cartpole")
    data = record(cart, "random", 0, samples=1000)
    warned = {}
    for step in (1, cart.model_step):
        cfg = FitConfig(model_step=step, iterations=5)
        pf, _ = run_fit(data, cart, cfg, progress=False)
        warned[step] = [w for w in pf.metadata.warnings if "even a constant action" in w]
        assert pf.metadata.model_step == step
    assert len(warned[1]) == 1
    assert "recorded failures come after" in warned[1][0] and "--model-step above 1" in warned[1][0]
    assert warned[cart.model_step] == []
