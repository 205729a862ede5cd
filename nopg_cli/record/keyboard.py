"""The keyboard recorder: a person drives the env in a pygame window.

While driving, the held keys choose the action at every step (at the env's fps). When the
env ends an episode it is written to disk at once; then → / n starts the next one, ← / r
throws that episode away and re-records it, Esc / q stops. While driving, n ends and keeps
the episode now, r restarts it, Esc / q / closing the window stops (dropping only the
unfinished episode).

Held keys are tracked from KEYDOWN/KEYUP events rather than ``pygame.key.get_pressed`` so
that the same loop runs from injected events (tests, ``SDL_VIDEODRIVER=dummy``) and from a
real keyboard.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from nopg_cli.demos import EpisodeBuffer
from nopg_cli.record.session import Session, noisy

KEEP_KEYS = {"right", "n"}
DISCARD_KEYS = {"left", "r"}
STOP_KEYS = {"escape", "q"}
OVERLAY_HEIGHT = 72
WINDOW_TITLE = "nopg record"

EventSource = Callable[[], Sequence[object]]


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
            obs = self.task.reset(self.env, self.rng)
            ep = EpisodeBuffer()
            ret = 0.0
            self.screen = None
            while len(self.session.episodes) < self.episodes:
                cmd = self._poll()
                if cmd == "stop":
                    break
                if cmd in ("keep", "discard"):
                    if cmd == "keep":
                        self.session.keep(ep, now=True)
                    obs, ep, ret = self.task.reset(self.env, self.rng), EpisodeBuffer(), 0.0
                    continue
                key_action = self.keymap.action(self.held)
                self.actions_taken.append(key_action)
                action = noisy(key_action, self.noise, self.rng, self.low, self.high)
                nxt, reward, term, trunc, _ = self.env.step(
                    action.astype(self.env.action_space.dtype)
                )
                nxt = np.asarray(nxt, dtype=np.float64)
                ep.add(obs, action, float(reward), nxt, term, trunc)
                obs, ret = nxt, ret + float(reward)
                self._draw(ep, ret, None)
                if term or trunc:
                    self.session.keep(ep, now=True)  # on disk before the person decides anything
                    # The end screen comes after the last episode too, so it can be re-recorded.
                    choice = self._end_screen(ep, ret, clock)
                    if choice == "discard":
                        self.session.discard_last()
                    if choice == "stop":
                        break
                    obs, ep, ret = self.task.reset(self.env, self.rng), EpisodeBuffer(), 0.0
                if self.fps:
                    clock.tick(self.fps)
        finally:
            self.env.close()
            pg.display.quit()
        return len(self.session.episodes)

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
        if self.screen is None:
            self.screen = pg.display.set_mode((w, h + OVERLAY_HEIGHT))
        self.screen.fill((20, 20, 28))
        self.screen.blit(pg.surfarray.make_surface(frame.swapaxes(0, 1)), (0, 0))
        shown = min(len(self.session.episodes) + 1, self.episodes)
        lines = [
            f"{self.task.name}   episode {shown}/{self.episodes}   step {len(ep)}   "
            f"return {ret:.1f}   noise std {self.noise:g}",
            f"{self.keymap.help}   |   n keep now, r restart, Esc/q stop",
        ]
        if prompt:
            lines.append(prompt)
        for i, text in enumerate(lines):
            colour = (255, 220, 90) if prompt and i == len(lines) - 1 else (230, 230, 230)
            self.screen.blit(self.font.render(text, True, colour), (8, h + 6 + 21 * i))
        pg.display.flip()
