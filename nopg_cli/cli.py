"""The ``nopg`` command line: parse options, call one function, print. No logic lives here."""

from __future__ import annotations

import functools
import math
import secrets
import signal
import sys
import threading
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click
import numpy as np

from nopg_cli import __version__, interrupts
from nopg_cli.errors import NopgError
from nopg_cli.files import check_writable, deferred_signals, refuse_existing, refuse_own_input

if TYPE_CHECKING:  # the CLI imports the package lazily, per command
    from nopg_cli.policy_metadata import PolicyMetadata

F = TypeVar("F", bound=Callable[..., Any])


class UserError(click.ClickException):
    """One line on stderr, exit 2, no traceback."""

    exit_code = 2

    def show(self, file: Any = None) -> None:
        click.echo(f"Error: {self.format_message()}", err=True, file=file)


class FiniteFloat(click.FloatRange):
    """A ``FloatRange`` that also refuses NaN and ±Inf (which compare False with any bound,
    so a plain range lets them through)."""

    def convert(self, value: Any, param: Any, ctx: Any) -> Any:
        rv = super().convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return rv


# One range for every seed: numpy, torch and gymnasium all take it as given.
SEED = click.IntRange(0, 2**32 - 1)


def user_errors(fn: F) -> F:
    """Turn ``NopgError`` (bad input) into a ``UserError``."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except NopgError as e:
            raise UserError(str(e)) from None
        except OSError as e:  # unwritable --out, full disk, ...: the file and the reason
            where = f"{e.filename}: " if e.filename else ""
            raise UserError(f"{where}{e.strerror or e}") from None

    return wrapper  # type: ignore[return-value]


class OneLineGroup(click.Group):
    """Usage errors (an unknown option, a value out of range) in one line too, like every
    other error: click's default prints the usage block and a hint around it."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except click.UsageError as e:
            where = f"nopg {ctx.invoked_subcommand}" if ctx.invoked_subcommand else "nopg"
            raise UserError(f"{e.format_message()} (see {where} --help)") from None
        except KeyboardInterrupt:
            self._interrupted(ctx)
        except Exception as e:
            # Python wraps an interrupt that lands in some places — a class body's
            # __set_name__, e.g. amid a lazy `from scipy import stats` in `nopg eval` — in
            # another exception (RuntimeError "Error calling __set_name__"): still Ctrl+C.
            if not _interrupt_caused(e):
                raise
            self._interrupted(ctx)

    @staticmethod
    def _interrupted(ctx: click.Context) -> None:
        # What a command had finished is on disk (atomic writes); the rest was not written.
        click.echo("interrupted: outputs not finished were not written", err=True)
        ctx.exit(130)


def _interrupt_caused(e: BaseException) -> bool:
    """Whether a KeyboardInterrupt is among ``e``'s causes or contexts."""
    seen: set[int] = set()
    cur: BaseException | None = e
    while cur is not None and id(cur) not in seen:
        if isinstance(cur, KeyboardInterrupt):
            return True
        seen.add(id(cur))
        cur = cur.__cause__ or cur.__context__
    return False


@click.group(cls=OneLineGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="nopg")
def main() -> None:
    """Learn controllers from a handful of demonstrations with NOPG
    (Nonparametric Off-Policy Policy Gradient)."""
    interrupts.RECEIVED.clear()  # a fresh command (tests run many in one process)
    if threading.current_thread() is threading.main_thread():
        # SIGTERM (a scheduler, `kill`) stops like Ctrl+C: each command saves what it has.
        signal.signal(signal.SIGTERM, interrupts.handler)
        signal.signal(signal.SIGINT, interrupts.handler)
        # A deferred signal's timer must not outlive its command (CliRunner runs the next).
        click.get_current_context().call_on_close(interrupts.cancel_retry)


SOURCES = ("keyboard", "script", "random", "grid")


class TaskListHelp(click.Command):
    """``{tasks}`` in the help text becomes the task registry's list, read only when the
    help is shown (the registry imports gymnasium)."""

    def format_help_text(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        from nopg_cli.tasks import known_tasks

        self.help = (self.help or "").replace("{tasks}", known_tasks())
        super().format_help_text(ctx, formatter)


@main.command(cls=TaskListHelp)
@click.argument("task")
@click.option(
    "--source",
    type=click.Choice(SOURCES),
    default="keyboard",
    show_default=True,
    help="keyboard: drive in a window; script: the task's scripted demonstrator; random: the "
    "thesis' random behaviour policy; grid: one transition per point of a state-action grid.",
)
@click.option(
    "--episodes",
    type=click.IntRange(min=1),
    default=10,
    show_default=True,
    help="Episodes to record (keyboard, script).",
)
@click.option(
    "--samples",
    type=click.IntRange(min=1),
    default=1000,
    show_default=True,
    help="Transitions to record (random).",
)
@click.option(
    "--grid",
    "grid_spec",
    default="20x20x2",
    show_default=True,
    help="Grid size per dimension (grid; pendulum: THETAxTHETADOTxACTIONS).",
)
@click.option(
    "--noise",
    type=FiniteFloat(min=0.0),
    default=None,
    help="Standard deviation σ of the Gaussian noise added to every action (then "
    "clipped to the bounds); recorded in the file. Default: the task's for keyboard "
    "and script (mountaincar 0.25 as in the thesis, pendulum 0.5, cartpole 1.0 V, "
    "lqr 0), 0 for random and grid.",
)
@click.option(
    "--seed",
    type=SEED,
    default=None,
    help="Seed for the env, noise and sources; default: a fresh one, stored in the file.",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Output .npz  [default: demos/TASK-SOURCE-TIMESTAMP.npz]",
)
@click.option(
    "--fps",
    type=FiniteFloat(min=0.0),
    default=None,
    help="Keyboard steps per second; default: the env's render fps; 0: unthrottled.",
)
@click.option(
    "--guide",
    "guide_path",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="A policy file: start each episode where that policy's rollouts leave its data "
    "(script, random; keyboard: a panel shows where and Enter accepts the start).",
)
@click.option(
    "--policy-drives",
    is_flag=True,
    help="With --guide: the guide policy drives each episode until an arrow key takes over "
    "(keyboard) or until its action is unsupported (script, random: from the usual "
    "starts); the file counts the policy's steps per episode (metadata policy_steps).",
)
@click.option("--force", is_flag=True, help="Overwrite an existing output file.")
@user_errors
def record(
    task: str,
    source: str,
    episodes: int,
    samples: int,
    grid_spec: str,
    noise: float | None,
    seed: int | None,
    out: Path | None,
    fps: float | None,
    guide_path: Path | None,
    policy_drives: bool,
    force: bool,
) -> None:
    """Record demonstrations of TASK into one .npz, rewritten after every finished episode.

    TASK is one of {tasks}.
    Keyboard: the arrow keys drive; after an episode -> / n next, <- / r re-record,
    Esc / q stop. Ctrl+C or a crash never loses a finished episode. With --guide, each
    episode first offers the start where the policy needs data: Enter / g there, u usual.
    \f
    (Long because click passes each option as a parameter; the work is ``_run_source``.)
    """
    from nopg_cli.record import headless
    from nopg_cli.record.session import Session
    from nopg_cli.tasks import get_task

    t = get_task(task)
    if noise is None:
        noise = t.noise_std if source in ("keyboard", "script") else 0.0
    if seed is None:
        seed = secrets.randbelow(2**31)
    if out is None:
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        out = Path("demos") / f"{t.name.replace('/', '_')}-{source}-{stamp}.npz"
    shape = None  # parsed before the session so that a bad grid writes nothing
    if source == "grid":
        try:
            shape = headless.parse_grid(grid_spec)
        except ValueError as e:
            raise NopgError(str(e)) from None
    if source == "keyboard":
        _require_display()  # before the guide's rollouts: they take a few seconds
    if policy_drives and guide_path is None:
        raise NopgError("--policy-drives needs --guide POLICY")
    if guide_path is not None and source == "grid":
        raise NopgError("--guide is for the keyboard, script and random sources, not grid")
    if guide_path is not None:
        refuse_own_input(out, [guide_path])
    rng = np.random.default_rng(seed)
    session = Session(
        t,
        out,
        force=force,
        source=source,
        action_noise_std=noise,
        seed=seed,
        fps=_fps_of(t, fps, source),
        **({"grid": grid_spec} if shape else {}),
        **({"guided_by": guide_path.name} if guide_path is not None else {}),
    )
    guide = None if guide_path is None else _load_guide(guide_path, t, seed)
    if guide is not None and source != "keyboard":
        guide.drives = policy_drives  # the keyboard's person decides when to take over
    try:
        _run_source(
            session, source, episodes, samples, shape, noise, rng, fps, guide, policy_drives
        )
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
    with deferred_signals():  # a second Ctrl+C waits for the last episodes to reach the disk
        session.flush()
    if not session.saved:
        click.echo("nothing recorded", err=True)
        sys.exit(1)
    click.echo(f"wrote {out}: {session.saved} episodes, {session.saved_transitions} transitions")


def _run_source(
    session: Any,
    source: str,
    episodes: int,
    samples: int,
    shape: tuple[int, ...] | None,
    noise: float,
    rng: np.random.Generator,
    fps: float | None,
    guide: Any = None,
    policy_drives: bool = False,
) -> None:
    """Record from ``source`` into ``session`` until its budget (or the person) says stop."""
    from nopg_cli.record import headless

    if source == "keyboard":
        from nopg_cli.record.keyboard import KeyboardRecorder

        visitation = None
        if guide is not None:
            from nopg_cli.evaluate import phase_maps

            maps = phase_maps(guide.model.pf, session.task, size=48)
            visitation = None if maps is None else maps.distribution
        KeyboardRecorder(
            session, episodes=episodes, noise=noise, rng=rng, fps=fps, guide=guide,
            visitation=visitation, policy_drives=policy_drives,
        ).run()  # fmt: skip
    else:
        eps = headless.source_episodes(
            session.task, source, noise, rng, episodes=episodes, samples=samples, shape=shape,
            guide=guide,
        )  # fmt: skip
        try:
            headless.record(session, eps, save_each=source != "grid")
        except ValueError as e:  # a grid shape the task cannot use
            raise NopgError(str(e)) from None


def _load_guide(path: Path, task: Any, seed: int) -> Any:
    """The guide for ``--guide``: the policy's rollouts and where they leave its data."""
    from nopg_cli.guide import GAP_U, check_guide_policy, make_guide
    from nopg_cli.policy import load_policy

    pf = load_policy(path)
    check_guide_policy(pf, task, path)  # before the message that it is being rolled out
    click.echo(f"guide: rolling out {path.name} to find where it leaves its data", err=True)
    try:
        guide = make_guide(pf, task, seed=seed)
    except NopgError as e:
        raise NopgError(e.problem, path) from None
    n, bad = len(guide.paths), sum(guide.failed)
    if guide.gaps:
        g = guide.gaps[0]
        off = sum(gap.u >= GAP_U for gap in guide.gaps)
        where = ", ".join(f"{k}={v:.3g}" for k, v in zip(task.state_labels, g.state, strict=False))
        click.echo(
            f"guide: of {n} rollouts of {path.name}, {bad} fail, {off} leave its data and "
            f"{len(guide.gaps) - off} fail within it; first start at {where} (step {g.step} "
            f"of a rollout)",
            err=True,
        )
    else:
        click.echo(
            f"guide: {n} rollouts of {path.name} never leave its data; usual starts", err=True
        )
    return guide


def _require_display() -> None:
    """The keyboard source needs a real window; pygame would silently fall back to an
    invisible one and wait forever for keys."""
    import os

    driver = os.environ.get("SDL_VIDEODRIVER", "")
    if driver in ("dummy", "offscreen") or not (
        driver or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        raise NopgError(
            "no display for the keyboard window; run under X/Wayland (or Xvfb), or use "
            "--source script / random / grid"
        )


def _fps_of(task: Any, fps: float | None, source: str) -> float:
    if fps is not None:
        return fps
    env = task.make_env()
    try:
        return float(env.metadata.get("render_fps", 30) or 30)
    finally:
        env.close()


@main.command()
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@user_errors
def info(files: tuple[Path, ...]) -> None:
    """Summarise demonstration FILES (or minari:ID): episodes, transitions, returns, lengths,
    state ranges."""
    from nopg_cli.demos import load_source, merge_demos, refuse_duplicates
    from nopg_cli.report import demos_summary

    refuse_duplicates(files)
    parts = [load_source(f) for f in files]
    click.echo(demos_summary(parts, merge_demos(parts) if len(parts) > 1 else None))


@main.group()
def minari() -> None:
    """Move demonstrations to and from local Minari datasets (Farama's offline-RL format).

    Datasets live under $MINARI_DATASETS_PATH (default ~/.minari/datasets); nopg never
    downloads one. `nopg fit minari:ID` fits a local dataset directly.
    """


@minari.command("export")
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--id", "dataset_id", required=True, help="Dataset id: [namespace/]name-vN.")
@click.option("--force", is_flag=True, help="Replace an existing dataset with this id.")
@user_errors
def minari_export(files: tuple[Path, ...], dataset_id: str, force: bool) -> None:
    """Write demonstration FILES (one task) as local Minari dataset --id."""
    from nopg_cli.demos import load_many
    from nopg_cli.minari_data import export_minari

    demos = load_many(files)
    folder = export_minari(demos, dataset_id, force=force)
    click.echo(f"wrote Minari dataset {dataset_id} ({demos.n_episodes} episodes) to {folder}")


@minari.command("import")
@click.argument("dataset_id")
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Demonstration file to write  [default: demos/ID.npz, '/' as '_']",
)
@click.option("--force", is_flag=True, help="Overwrite an existing --out file.")
@user_errors
def minari_import(dataset_id: str, out: Path | None, force: bool) -> None:
    """Write local Minari dataset DATASET_ID (a Box-space env) as a demonstration file."""
    from nopg_cli.demos import save_demos
    from nopg_cli.minari_data import PREFIX, check_id, dataset_files, load_minari

    dataset_id = dataset_id.removeprefix(PREFIX)
    check_id(dataset_id)
    out = out or Path("demos") / f"{dataset_id.replace('/', '_')}.npz"
    refuse_own_input(out, dataset_files(dataset_id))
    refuse_existing(out, force)
    check_writable(out)
    demos = load_minari(dataset_id)
    save_demos(out, demos, overwrite=force)
    click.echo(f"wrote {out}: {demos.n_episodes} episodes, {demos.n} transitions of {demos.task}")


@main.command("eval")
@click.argument("policy", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--episodes",
    type=click.IntRange(min=1),
    default=None,
    help="Evaluation episodes  [default: the task's protocol, e.g. 20 for mountaincar]",
)
@click.option("--seed", type=SEED, default=0, show_default=True, help="Seed of the start states.")
@click.option(
    "--horizon",
    type=click.IntRange(min=1),
    default=None,
    help="Steps per episode  [default: the task's protocol]",
)
@click.option(
    "--sample",
    is_flag=True,
    help="NOPG-S: draw actions from the policy instead of taking its mean.",
)
@click.option(
    "--rrd",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write a Rerun recording (frames, trajectories, value and state maps).",
)
@click.option(
    "--png",
    "png_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Write value map, state distribution and trajectories as PNGs.",
)
@click.option(
    "--no-rollout",
    is_flag=True,
    help="Safety preview only: the model's predictions, without running the policy.",
)
@click.option("--force", is_flag=True, help="Overwrite existing --rrd / --png outputs.")
@user_errors
def evaluate_cmd(
    policy: Path,
    episodes: int | None,
    seed: int,
    horizon: int | None,
    sample: bool,
    rrd: Path | None,
    png_dir: Path | None,
    no_rollout: bool,
    force: bool,
) -> None:
    """Roll out POLICY with its task's evaluation protocol and show how good it is and why.

    Prints returns (95% CI), success rate and length next to the model's own estimate J_hat
    (same discounting), a warning where J_hat overrates the rollouts, and the share of the
    model's predicted decisions taken where the demonstrations do not support them.
    \f
    (Long because click passes each option as a parameter.)
    """
    from nopg_cli.evaluate import build_eval_data
    from nopg_cli.policy import check_fits_task, load_policy
    from nopg_cli.report import eval_summary
    from nopg_cli.tasks import get_task

    interrupts.raise_if_interrupted()  # a signal deferred while the imports ran

    pf = load_policy(policy)
    task = get_task(pf.metadata.task, policy)
    check_fits_task(pf, task, policy)
    pngs = ("value_map.png", "state_distribution.png", "phase_trajectories.png")
    outputs = [] if rrd is None else [rrd]
    outputs += [] if png_dir is None else [png_dir / name for name in pngs]
    for target in outputs:
        refuse_own_input(target, [policy])
        refuse_existing(target, force)
        check_writable(target)  # before the rollouts, not after
    data = build_eval_data(
        pf,
        task,
        episodes=episodes or task.eval_episodes,
        seed=seed,
        horizon=horizon,
        sample=sample,
        render=rrd is not None,
        rollouts=not no_rollout,
    )
    click.echo(eval_summary(str(policy), data.summary))
    if rrd is not None:
        from nopg_cli.viz import write_recording

        write_recording(rrd, data)
        click.echo(f"wrote {rrd}  (open with: rerun {rrd})")
    if png_dir is not None:
        from nopg_cli.plots import write_pngs

        for p in write_pngs(png_dir, data):
            click.echo(f"wrote {p}")


def _floats(value: str | None) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        return tuple(float(v) for v in value.split(","))
    except ValueError:
        raise NopgError(f"{value!r} is not a comma-separated list of numbers") from None


@main.command()
@click.argument("files", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--variant",
    type=click.Choice(["d", "s"]),
    default="d",
    show_default=True,
    help="d: deterministic policy (NOPG-D); s: stochastic Gaussian policy (NOPG-S).",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Policy file to write  [default: policies/TASK-nopg-VARIANT.pt]",
)
@click.option(
    "--iterations",
    type=click.IntRange(min=0),
    default=500,
    show_default=True,
    help="Policy updates (Adam steps on the model's return).",
)
@click.option(
    "--lr",
    type=FiniteFloat(0, 1, min_open=True),  # Adam's step per weight; above 1 it only diverges
    default=1e-2,
    show_default=True,
    help="Adam learning rate.",
)
@click.option(
    "--gamma",
    type=FiniteFloat(0.0, 1.0, max_open=True),
    default=None,
    help="Discount factor  [default: the task's, from the thesis]",
)
@click.option(
    "--mirror/--no-mirror",
    default=None,
    help="Also fit the transitions' mirror images, where the task declares a sign symmetry "
    "of its dynamics and reward  [default: whenever it does: cartpole]",
)
@click.option(
    "--model-step",
    type=click.IntRange(min=1),
    default=None,
    help="Environment steps fitted as one model transition (their mean action, discounted "
    "reward sum, gamma**K); for fast control rates, where one step moves the state by far "
    "less than a kernel bandwidth  [default: the task's, 20 for cartpole, else 1]",
)
@click.option(
    "--seed",
    type=SEED,
    default=0,
    show_default=True,
    help="Seed: the same seed gives the same policy on CPU.",
)
@click.option(
    "--device",
    type=click.Choice(["cpu", "cuda"]),
    default="cpu",
    show_default=True,
    help="Where the policy network, kernels and gradient run (the sparse solve is always on CPU).",
)
@click.option(
    "--precision",
    type=click.Choice(["auto", "float64", "float32"]),
    default="auto",
    show_default=True,
    help="Of the kernels and gradient; auto: float64 up to 2000 transitions, float32 above "
    "(iterative solve to 1e-4).",
)
@click.option(
    "--solver",
    type=click.Choice(["auto", "direct", "krylov"]),
    default="auto",
    show_default=True,
    help="For the Bellman equations: direct (sparse LU, exact), krylov (BiCGSTAB to 1e-4, "
    "warm-started), auto (LU while its fill stays small, else krylov).",
)
@click.option(
    "--k",
    type=click.IntRange(min=1),
    default=None,
    help="Entries kept per row of P  [default: k* from --kl-delta, re-checked]",
)
@click.option(
    "--kl-delta",
    type=FiniteFloat(min=0, min_open=True),
    default=0.01,
    show_default=True,
    help="Mean per-row KL allowed for sparsification (Eq. 51).",
)
@click.option(
    "--candidates",
    type=click.IntRange(min=1),
    default=128,
    show_default=True,
    help="State-kernel neighbours considered per row (found once with a KD-tree).",
)
@click.option(
    "--state-bandwidth",
    default=None,
    help="Comma-separated state bandwidths (one, or one per dimension)  "
    "[default: Silverman + 5-fold CV]",
)
@click.option(
    "--action-bandwidth",
    default=None,
    help="Comma-separated action bandwidths  [default: CV, then widened]",
)
@click.option("--state-factor", default=None, help="Multiply the state bandwidths.")
@click.option(
    "--action-factor",
    default=None,
    help="Multiply the action bandwidths (CV and bound-relative shape, or --action-bandwidth) "
    "instead of the automatic widening.",
)
@click.option(
    "--pessimism",
    type=FiniteFloat(0.0, 1.0),
    default=1.0,
    show_default=True,
    help="How much of a row's mass the model gives, where the data do not support the "
    "policy's action, to an absorbing state worth the worst return the data allow "
    "(0: the thesis' model, which trusts the nearest data everywhere).",
)
@click.option(
    "--support-bandwidth",
    default=None,
    help="Comma-separated action bandwidths of the support measure  [default: CV's, "
    "before widening]",
)
@click.option(
    "--support-widening",
    type=FiniteFloat(0.0, 1.0),
    default=0.5,
    show_default=True,
    help="The support measure's action bandwidth is CV's times the gradient's widening to "
    "this power (0: CV's own, 1: the gradient's, which trusts actions further from the "
    "demonstrated ones; ignored with --support-bandwidth, and a no-op with "
    "--action-bandwidth or --action-factor, which replace the widening).",
)
@click.option(
    "--gradient",
    type=click.Choice(["adjusted", "exact"]),
    default=None,
    help="NOPG-D's action gradient: the model's exact one (the thesis' Eq. 45), or adjusted "
    "for what the neighbouring samples' state offsets explain (demonstrators act by state, "
    "so the exact one can credit an action with the state's effect)  [default: NOPG-D "
    "adjusts where the state explains a fifth of the demonstrated actions, NOPG-S exact]",
)
@click.option(
    "--refit",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="A policy fitted before (e.g. on some of these files): continue from its weights "
    "where the model rates them above a fresh start, and say what changed.",
)
@click.option("--force", is_flag=True, help="Overwrite an existing policy file.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@user_errors
def fit(
    files: tuple[Path, ...],
    out: Path | None,
    refit: Path | None,
    force: bool,
    quiet: bool,
    **options: Any,
) -> None:
    """Learn a policy from demonstration FILES (one task; minari:ID for a local Minari
    dataset) with NOPG.

    Bandwidths and the sparsity k are chosen automatically; the progress bar shows the
    model's return estimate J and k. Ctrl+C (or SIGTERM) during the updates stops and saves
    the policy so far; during the preparation before them it stops with nothing written.
    """
    from nopg_cli.demos import load_many
    from nopg_cli.fit import run_fit
    from nopg_cli.policy import save_fitted
    from nopg_cli.tasks import get_task

    interrupts.raise_if_interrupted()  # a signal deferred while the imports ran

    demos = load_many(files)
    task = get_task(demos.task, ", ".join(map(str, files)))
    variant = options["variant"]
    out = out or Path("policies") / f"{task.name.replace('/', '_')}-nopg-{variant}.pt"
    refuse_own_input(out, (*files, *([refit] if refit else [])))
    refuse_existing(out, force)
    previous = None if refit is None else _previous_policy(refit, task.name)
    check_writable(out)  # before minutes of fitting, not after
    if options["device"] == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise NopgError("--device cuda: no CUDA device is available")
    cfg = _fit_config(options)
    try:
        pf, state = run_fit(
            demos,
            task,
            cfg,
            progress=not quiet,
            previous=None if previous is None else previous.net,
        )
    except KeyboardInterrupt:
        click.echo("interrupted before the first policy update: nothing to save", err=True)
        sys.exit(130)
    save_fitted(out, pf, overwrite=force)
    click.echo(_fit_summary(out, pf.metadata))
    if previous is not None and refit is not None:
        click.echo(_refit_summary(refit, previous.metadata, pf.metadata))
    for line in pf.metadata.warnings:
        click.echo(f"warning: {', '.join(map(str, files))}: {line}", err=True)
    if state.stop_reason:
        click.echo(f"stopped early: {state.stop_reason}; saved the last good policy", err=True)
        if state.stop_reason != "interrupted":
            sys.exit(1)


def _previous_policy(path: Path, task: str) -> Any:
    """``--refit``'s policy file, checked to be of ``task``."""
    from nopg_cli.policy import load_policy

    pf = load_policy(path, need_model=False)
    if pf.metadata.task != task:
        raise NopgError(f"--refit: a policy for task {pf.metadata.task!r}, not {task!r}", path)
    return pf


def _refit_summary(path: Path, old: PolicyMetadata, new: PolicyMetadata) -> str:
    """What ``--refit`` changed: the start kept, Ĵ (and where it lies between the worst and
    the best return each model's data allow), the supported share, the data."""
    tried = (new.selection or {}).get("starts_tried", {})
    kept = "previous" in tried and "previous_rejected" not in tried
    how = "continued from its weights" if kept else "a fresh start rated higher than its weights"

    def standing(m: PolicyMetadata) -> str:
        sp = m.support
        if m.j_hat is None:
            return "J_hat ?"
        out = f"J_hat {m.j_hat:.4g}"
        if sp is not None and sp.top_value is not None and sp.top_value != sp.halt_value:
            share = (m.j_hat - sp.halt_value) / (sp.top_value - sp.halt_value)
            out += f" ({int(round(100 * share))}% of the way from the worst return to the best)"
        return out

    def supported(m: PolicyMetadata) -> str:
        off = None if m.support is None else m.support.off_data
        return "?" if off is None else f"{100 * (1 - off):.0f}%"

    return (
        f"refit of {path.name} ({how}): {standing(old)} -> {standing(new)}; predicted "
        f"visits supported {supported(old)} -> {supported(new)}; transitions {old.n} -> {new.n}"
    )


def _fit_summary(out: Path, m: PolicyMetadata) -> str:
    """fit's one line on what it wrote."""
    sp = m.support
    supported = (
        f"{100 * (1 - sp.off_data):.0f}% of its predicted visits supported by the data"
        if sp is not None and sp.off_data is not None
        else "support of its predicted visits not measured"
    )
    what = f"{m.n} transitions" + (f" of {m.model_step} steps" if m.model_step > 1 else "")
    what += " (with their mirror images)" if m.mirrored else ""
    return (
        f"wrote {out}: NOPG-{m.variant.upper()} on {what}, "
        f"J_hat {m.j_hat:.4g}, k {m.k}, h_s {_fmt(m.h_s)}, "
        f"h_a {_fmt(m.h_a)} (widened x{_fmt(m.action_widening)}), "
        + (f"{m.gradient} gradient, " if m.gradient is not None else "")
        + supported
        + (f" (pessimism {sp.pessimism:g})" if sp is not None else "")
    )


# fit's options that take comma-separated numbers (one per dimension).
LIST_OPTIONS = (
    "state_bandwidth",
    "action_bandwidth",
    "state_factor",
    "action_factor",
    "support_bandwidth",
)


def _fit_config(options: dict[str, Any]) -> Any:
    """``FitConfig`` from fit's options: each is named after its field (a test checks)."""
    from nopg_cli.fit import FitConfig

    values: dict[str, Any] = {k: _floats(v) if k in LIST_OPTIONS else v for k, v in options.items()}
    return FitConfig(**values)


def _fmt(values: list[float]) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"


@main.command()
@click.argument("policy", type=click.Path(dir_okay=False, path_type=Path))
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["torchscript", "pt2", "onnx"]),
    default="torchscript",
    show_default=True,
    help="torchscript: libtorch's torch::jit::load (see examples/cpp); pt2: torch.export; "
    "onnx: onnxruntime and friends (needs the onnx extras).",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="File to write  [default: POLICY with suffix .ts.pt / .pt2 / .onnx]",
)
@click.option("--force", is_flag=True, help="Overwrite an existing output file.")
@user_errors
def export(policy: Path, fmt: str, out: Path | None, force: bool) -> None:
    """Write POLICY as a file a controller loads without Python: raw observations in,
    bounded actions out (float64; NOPG-S gives its mean action).

    The file is reloaded in a fresh process and checked against the policy on observations
    spread over the task's state bounds; a mismatch above 1e-5 is an error.
    """
    from nopg_cli.export import export_policy

    interrupts.raise_if_interrupted()  # a signal deferred while the imports ran

    r = export_policy(policy, fmt, out, force=force)
    click.echo(
        f"wrote {r.path} ({r.format}, {r.metadata['task']} NOPG-{r.metadata['variant'].upper()}, "
        f"obs {r.metadata['obs_dim']} -> action {r.metadata['act_dim']}): fresh-process parity "
        f"max |diff| {r.max_abs_diff:.3g} over {r.n_observations} observations"
    )


if __name__ == "__main__":  # pragma: no cover
    main()
