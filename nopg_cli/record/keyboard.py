"""The keyboard recorder: a person drives the env in a pygame window.

While driving, the held keys choose the action at every step (at the env's fps). When the
env ends an episode it is written to disk at once; then → / n starts the next one, ← / r
throws that episode away and re-records it, Esc / q stops. While driving, n ends and keeps
the episode now, r restarts it, Esc / q / closing the window stops (dropping only the
unfinished episode).

With a guide (``--guide POLICY``) a panel beside the env shows the phase plane: where the
policy acts without support, its predicted visitation and rollouts, the demonstrations so
far; each episode then first offers the most needed start state — Enter / g starts there,
u from the task's usual starts — and the panel is redrawn as episodes are kept.

Held keys are tracked from KEYDOWN/KEYUP events rather than ``pygame.key.get_pressed`` so
that the same loop runs from injected events (tests, ``SDL_VIDEODRIVER=dummy``) and from a
real keyboard.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from nopg_cli.demos import EpisodeBuffer
from nopg_cli.record.session import Session, noisy

if TYPE_CHECKING:
    from nopg_cli.guide import Guide

KEEP_KEYS = {"right", "n"}
DISCARD_KEYS = {"left", "r"}
STOP_KEYS = {"escape", "q"}
GUIDED_KEYS = {"return", "enter", "g"}
PANEL_LEGEND = (
    "red: the policy acts without data",
    "blue: predicted visits, green: rollouts",
    "grey: demonstrations, ring: start",
)
USUAL_KEYS = {"u"}
OVERLAY_HEIGHT = 72
WINDOW_TITLE = "nopg record"

EventSource = Callable[[], Sequence[object]]


class _Stop(Exception):
    """The person stopped on the guided-start screen."""


class KeyboardRecorder:
    """Runs the window loop for ``session``; ``events`` replaces ``pygame.event.get`` in
    tests, ``fps=0`` runs unthrottled."""

    def __init__(
        self,
        session: Session,
        *,
        episodes: int,
        noise: float,
        rng: np.random.Generator,
        fps: float | None = None,
        events: EventSource | None = None,
        guide: Guide | None = None,
        visitation: np.ndarray | None = None,
        policy_drives: bool = False,
    ) -> None:
        self.session = session
        self.task = session.task
        if self.task.keymap is None:
            from nopg_cli.errors import NopgError

            raise NopgError(f"task {self.task.name!r} has no keyboard map; use --source script")
        self.keymap = self.task.keymap
        self.episodes = episodes
        self.noise = noise
        self.rng = rng
        self.env = self.task.make_env(render_mode="rgb_array")
        self.fps = self.env.metadata.get("render_fps", 30) if fps is None else fps
        self.low, self.high = self.task.action_bounds()
        self.held: set[str] = set()
        self.actions_taken: list[np.ndarray] = []  # the noise-free key actions, for tests
        import pygame

        self.pg = pygame
        self.events = events or pygame.event.get
        self.screen: Any = None  # the window, made on the first frame (its size is the frame's)
        self.guide, self.visitation = guide, visitation  # μ̂ on the panel's grid (phase_maps)
        self.panel: Any = None
        self.start_state: np.ndarray | None = None  # the proposed start shown on the panel
        self.starts_taken: list[str] = []  # "guided" / "usual" per episode, for tests
        self.window_size = (0, 0)
        # DAgger by keyboard: the guide's policy drives each episode until any key of the
        # keymap is pressed; from then on the person does (``EpisodeBuffer.policy_steps``).
        self.policy_drives = policy_drives and guide is not None
        self.policy_driving = False
        self.bound_keys = {name for name, _ in self.keymap.bindings}
        if self.policy_drives:
            from nopg_cli.evaluate import policy_actions

            self.policy_act = policy_actions(guide.model.pf.net)  # type: ignore[union-attr]

    # -- the loop -------------------------------------------------------------------------
    def run(self) -> int:
        """Record until ``episodes`` are kept or the user stops; returns the number kept."""
        pg = self.pg
        pg.display.init()
        pg.font.init()
        pg.display.set_caption(WINDOW_TITLE)
        self.font = pg.font.Font(None, 22)
        clock = pg.time.Clock()
        try:
            obs = self._begin(clock)
            ep = EpisodeBuffer()
            ret = 0.0
            self.screen = None
            while len(self.session.episodes) < self.episodes:
                cmd = self._poll()
                if cmd == "stop":
                    break
                if cmd in ("keep", "discard"):
                    if cmd == "keep":
                        self._kept(ep)
                    if len(self.session.episodes) >= self.episodes:
                        break
                    obs, ep, ret = self._begin(clock), EpisodeBuffer(), 0.0
                    continue
                key_action = self.keymap.action(self.held)
                if self.policy_driving and self.held & self.bound_keys:
                    self.policy_driving = False  # the person takes over for good
                if self.policy_driving:
                    key_action = np.clip(self.policy_act(obs), self.low, self.high)
                self.actions_taken.append(key_action)
                action = noisy(key_action, self.noise, self.rng, self.low, self.high)
                nxt, reward, term, trunc, _ = self.env.step(
                    action.astype(self.env.action_space.dtype)
                )
                nxt = np.asarray(nxt, dtype=np.float64)
                ep.add(obs, action, float(reward), nxt, term, trunc)
                if self.policy_driving:
                    ep.policy_steps = len(ep)
                obs, ret = nxt, ret + float(reward)
                self._draw(ep, ret, None)
                if term or trunc:
                    self.session.keep(ep, now=True)  # on disk before the person decides anything
                    # The end screen comes after the last episode too, so it can be re-recorded.
                    choice = self._end_screen(ep, ret, clock)
                    if choice == "discard":
                        self.session.discard_last()
                    else:
                        self._learn(ep)
                    if choice == "stop":
                        break
                    if len(self.session.episodes) >= self.episodes:
                        break
                    obs, ep, ret = self._begin(clock), EpisodeBuffer(), 0.0
                if self.fps:
                    clock.tick(self.fps)
        except _Stop:
            pass
        finally:
            self.env.close()
            pg.display.quit()
        return len(self.session.episodes)

    def _kept(self, ep: EpisodeBuffer) -> None:
        self.session.keep(ep, now=True)
        self._learn(ep)

    def _learn(self, ep: EpisodeBuffer) -> None:
        """A kept episode is data now: re-judge the guide's gaps, redraw the panel."""
        if self.guide is not None and len(ep):
            self.guide.add_episode(ep)
            self.panel = None

    def _begin(self, clock) -> np.ndarray:
        """Start an episode: with a guide that has a gap, offer its start state first."""
        self.policy_driving = self.policy_drives
        gap = self.guide.peek() if self.guide is not None else None
        if gap is None:
            self.start_state = None
            return self.task.reset(self.env, self.rng)
        from nopg_cli.tasks.base import StartsAt, require

        self.start_state = gap.state
        self.panel = None
        obs = require(self.task, StartsAt).start_at(self.env, self.rng, gap.state)
        self.held.clear()
        prompt = "guided start (yellow ring): Enter / g start here,  u usual start"
        while True:
            self._draw(EpisodeBuffer(), 0.0, prompt)
            for ev in self.events():
                kind = self._event(ev)
                if kind == "quit":
                    raise _Stop
                if kind is None or not kind[0]:
                    continue
                if kind[1] in STOP_KEYS:
                    raise _Stop
                if kind[1] in GUIDED_KEYS:
                    self.guide.next_gap()  # type: ignore[union-attr]
                    self.starts_taken.append("guided")
                    return obs
                if kind[1] in USUAL_KEYS:
                    self.starts_taken.append("usual")
                    self.start_state = None
                    self.panel = None
                    return self.task.reset(self.env, self.rng)
            clock.tick(self.fps or 200)

    def _poll(self) -> str | None:
        """Handle pending events while driving; returns a command or None."""
        cmd = None
        for ev in self.events():
            kind = self._event(ev)
            if kind == "quit":
                return "stop"
            if not isinstance(kind, tuple):  # None: not a key event
                continue
            down, name = kind
            if down:
                self.held.add(name)
                if name in STOP_KEYS:
                    return "stop"
                if name == "n":
                    cmd = "keep"
                elif name == "r":
                    cmd = "discard"
            else:
                self.held.discard(name)
        return cmd

    def _end_screen(self, ep: EpisodeBuffer, ret: float, clock) -> str:
        """Wait for keep / discard / stop after the env ended an episode."""
        self.held.clear()
        while True:
            self._draw(ep, ret, "episode over: -> / n next,  <- / r re-record,  Esc / q stop")
            for ev in self.events():
                kind = self._event(ev)
                if kind == "quit":
                    return "stop"
                if kind is None or not kind[0]:
                    continue
                name = kind[1]
                if name in STOP_KEYS:
                    return "stop"
                if name in KEEP_KEYS:
                    return "keep"
                if name in DISCARD_KEYS:
                    return "discard"
            clock.tick(self.fps or 200)

    def _event(self, ev) -> str | tuple[bool, str] | None:
        pg = self.pg
        if ev.type == pg.QUIT:
            return "quit"
        if ev.type in (pg.KEYDOWN, pg.KEYUP):
            return ev.type == pg.KEYDOWN, pg.key.name(ev.key)
        return None

    # -- drawing --------------------------------------------------------------------------
    def _draw(self, ep: EpisodeBuffer, ret: float, prompt: str | None) -> None:
        pg = self.pg
        frame = np.asarray(self.env.render())
        h, w = frame.shape[:2]
        panel = self._panel()
        pw = 0 if panel is None else panel.image.shape[1]
        h = max(h, 0 if panel is None else panel.image.shape[0] + 18 * (len(PANEL_LEGEND) + 1) + 8)
        if self.screen is None:
            self.window_size = (w + pw, h + OVERLAY_HEIGHT)
            self.screen = pg.display.set_mode(self.window_size)
        self.screen.fill((20, 20, 28))
        self.screen.blit(pg.surfarray.make_surface(frame.swapaxes(0, 1)), (0, 0))
        if panel is not None:
            self.screen.blit(pg.surfarray.make_surface(panel.image.swapaxes(0, 1)), (w, 0))
            plane = self.task.phase_plane
            assert plane is not None  # a panel implies a plane
            (lu, *_), (lv, *_) = plane.axes
            for i, text in enumerate((*PANEL_LEGEND, f"axes: {lu} to the right, {lv} up")):
                y = panel.image.shape[0] + 4 + 18 * i
                self.screen.blit(self.font.render(text, True, (200, 200, 200)), (w + 8, y))
            if len(ep):  # where the car / pole is now
                c, r = panel.pixel(plane.from_obs(np.stack(ep.next_observations[-1:])))[0]
                pg.draw.circle(self.screen, (255, 255, 255), (int(w + c), int(r)), 4, 1)
        shown = min(len(self.session.episodes) + 1, self.episodes)
        lines = [
            f"{self.task.name}   episode {shown}/{self.episodes}   step {len(ep)}   "
            f"return {ret:.1f}   noise std {self.noise:g}",
            f"{self.keymap.help}   |   n keep now, r restart, Esc/q stop",
        ]
        if self.policy_driving and not prompt:
            lines.append("the policy drives: press an arrow key to take over")
        if prompt:
            lines.append(prompt)
        for i, text in enumerate(lines):
            colour = (255, 220, 90) if prompt and i == len(lines) - 1 else (230, 230, 230)
            self.screen.blit(self.font.render(text, True, colour), (8, h + 6 + 21 * i))
        pg.display.flip()

    def _panel(self):
        """The guide's panel, redrawn only after the data or the proposed start changed."""
        if self.guide is None:
            return None
        if self.panel is None:
            from nopg_cli.record.guide_panel import draw_panel

            self.panel = draw_panel(self.guide, self.task, self.visitation, self.start_state)
        return self.panel
