"""The thesis' policy networks and the policy file.

Networks (thesis §5, App. C): one hidden layer of 50 ReLU units. NOPG-D outputs
``centre + half_range · tanh(f(s))``; NOPG-S is a Gaussian with that mean and standard
deviation ``half_range · sigmoid(g(s))``. Observations are standardised inside the network
with the training data's mean and spread, so the module maps raw observations to bounded
actions by itself.

The policy file (``.pt``, format version 1) is a plain dict of tensors and one JSON string,
written with ``torch.save`` and read with ``torch.load(weights_only=True)`` — no pickled
code is ever executed. Keys: ``format_version``, ``metadata`` (JSON of ``PolicyMetadata``:
task, variant, dims, bounds, bandwidths, k, γ, data fingerprint, history, config, version),
``state_dict.*`` (network weights) and ``model.*`` (support states/actions, q, μ, h_s, h_a)
so that ``eval`` can draw V̂(s) = ε(s)ᵀq and μ̂(s) = ε(s)ᵀμ without the demonstration files.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
import zipfile
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from nopg_cli.demos import MAX_MAGNITUDE, MAX_REACH
from nopg_cli.errors import NopgError, first_line
from nopg_cli.files import atomic_target, refuse_existing, write_serialised
from nopg_cli.optim import Adam
from nopg_cli.policy_metadata import EVAL_FIELDS, PolicyMetadata

FORMAT_VERSION = 1
HIDDEN = 50
REQUIRED_MODEL = ("support_states", "support_actions", "q", "mu", "h_s", "h_a")


class PolicyNet(nn.Module):
    """obs (m, dS) → actions; ``forward`` is the deterministic (mean) action, (m, dA)."""

    centre: Tensor
    half_range: Tensor
    obs_mean: Tensor
    obs_scale: Tensor

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        low: np.ndarray,
        high: np.ndarray,
        obs_mean: np.ndarray,
        obs_scale: np.ndarray,
        stochastic: bool,
    ) -> None:
        super().__init__()
        self.stochastic = stochastic
        self.body = nn.Sequential(nn.Linear(obs_dim, HIDDEN), nn.ReLU())
        self.mean_head = nn.Linear(HIDDEN, act_dim)
        self.std_head = nn.Linear(HIDDEN, act_dim) if stochastic else None
        f = torch.float64
        self.register_buffer("centre", torch.as_tensor((high + low) / 2, dtype=f))
        self.register_buffer("half_range", torch.as_tensor((high - low) / 2, dtype=f))
        self.register_buffer("obs_mean", torch.as_tensor(obs_mean, dtype=f))
        self.register_buffer("obs_scale", torch.as_tensor(obs_scale, dtype=f))

    def _features(self, obs: Tensor) -> Tensor:
        return self.body((obs - self.obs_mean) / self.obs_scale)

    def _mean(self, z: Tensor) -> Tensor:
        return self.centre + self.half_range * torch.tanh(self.mean_head(z))

    def forward(self, obs: Tensor) -> Tensor:
        return self._mean(self._features(obs))

    def mean_std(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """(m, dA) mean and standard deviation (zeros for a deterministic policy)."""
        z = self._features(obs)
        mean = self._mean(z)
        if self.std_head is None:
            return mean, torch.zeros_like(mean)
        return mean, self.half_range * torch.sigmoid(self.std_head(z))

    def draws(self, obs: Tensor, eta: Tensor | None) -> Tensor:
        """(m, Z, dA) reparameterised action draws a = f(s) + η·g(s) (Eq. 52); η: (m, Z, dA).

        A deterministic policy (or ``eta=None``) gives its action once, Z = 1.
        """
        mean, std = self.mean_std(obs)
        if not self.stochastic or eta is None:
            return mean.unsqueeze(1)
        return mean.unsqueeze(1) + eta * std.unsqueeze(1)


def make_policy(
    variant: str, obs: np.ndarray, low: np.ndarray, high: np.ndarray, seed: int
) -> PolicyNet:
    """A freshly initialised (seeded) policy for data observations obs (n, dS)."""
    scale = obs.std(axis=0)
    scale = np.where(scale > 1e-12, scale, 1.0)
    torch.manual_seed(seed)
    net = PolicyNet(obs.shape[1], len(low), low, high, obs.mean(axis=0), scale, variant == "s")
    return net.double()


def clone_actions(
    net: PolicyNet,
    obs: np.ndarray,
    actions: np.ndarray,
    steps: int,
    lr: float = 1e-2,
    max_points: int = 5000,
    seed: int = 0,
) -> PolicyNet:
    """Behaviour cloning: fit the policy's (mean) action to the demonstrated ones, full
    batch, ``steps`` Adam steps on ‖π(s) − a‖² over at most ``max_points`` samples (a seeded
    subsample). obs: (n, dS); actions: (n, dA), clipped to the policy's range first."""
    rng = np.random.default_rng(seed)
    if len(obs) > max_points:
        sel = rng.choice(len(obs), max_points, replace=False)
        obs, actions = obs[sel], actions[sel]
    low = (net.centre - net.half_range).detach().numpy()
    high = (net.centre + net.half_range).detach().numpy()
    o = torch.as_tensor(obs, dtype=torch.float64)
    a = torch.as_tensor(np.clip(actions, low, high), dtype=torch.float64)
    opt = Adam(net.parameters(), lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        loss = ((net(o) - a) ** 2).mean()
        loss.backward()
        opt.step()
    return net


@dataclass
class PolicyFile:
    """A loaded policy: the network, its metadata, and the NOPG model snapshot."""

    net: PolicyNet
    metadata: PolicyMetadata
    model: dict[str, Tensor]


def non_finite(pf: PolicyFile) -> str | None:
    """The name of the first weight, model array or Ĵ of ``pf`` that holds NaN or Inf."""
    j_hat = pf.metadata.j_hat
    if j_hat is not None and not (isinstance(j_hat, (int, float)) and math.isfinite(j_hat)):
        return "J_hat"
    tensors = {**{f"state_dict.{k}": v for k, v in pf.net.state_dict().items()}, **pf.model}
    for name, t in tensors.items():
        t = torch.as_tensor(t)
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            return name
    return None


def refuse_non_finite(pf: PolicyFile, path: str | Path) -> None:
    bad = non_finite(pf)
    if bad is not None:
        raise NopgError(
            f"the fit produced NaN or Inf in {bad}: nothing written (check the data's "
            "magnitudes and any bandwidth options)",
            path,
        )


def save_policy(path: str | Path, pf: PolicyFile, *, overwrite: bool = False) -> Path:
    """Write atomically; refuse to replace an existing file unless ``overwrite``, and refuse
    a policy with non-finite numbers (nothing could load it)."""
    path = Path(path)
    refuse_existing(path, overwrite)
    refuse_non_finite(pf, path)
    return _write_policy(path, pf)


def _write_policy(path: Path, pf: PolicyFile) -> Path:
    """The atomic write itself (``save_policy`` and ``save_fitted`` check first)."""
    blob: dict[str, Any] = {
        "format_version": torch.tensor(FORMAT_VERSION),
        "metadata": json.dumps(pf.metadata.to_dict(), sort_keys=True),
    }
    blob.update({f"state_dict.{k}": v.detach().cpu() for k, v in pf.net.state_dict().items()})
    blob.update({f"model.{k}": torch.as_tensor(v).detach().cpu() for k, v in pf.model.items()})
    buf = io.BytesIO()  # in memory first: ``files.write_serialised``
    torch.save(blob, buf)
    with atomic_target(path) as tmp:
        write_serialised(tmp, buf.getbuffer())
    return path


def save_fitted(path: str | Path, pf: PolicyFile, *, overwrite: bool = False) -> Path:
    """``save_policy``, and if ``path`` cannot be written after all (the disk filled, another
    fit wrote it meanwhile), save the finished fit under a rescue name and say where in the
    ``NopgError``: minutes of fitting are never lost to a late write error."""
    path = Path(path)
    refuse_non_finite(pf, path)  # nothing to rescue
    try:
        refuse_existing(path, overwrite)  # re-checked: another fit may have written it
        return _write_policy(path, pf)
    except (OSError, NopgError) as e:
        why = e.problem if isinstance(e, NopgError) else (e.strerror or str(e))
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    name = f"{path.stem}.rescued-{stamp}-{os.getpid()}{path.suffix}"
    for folder in (path.parent, Path.cwd(), Path(tempfile.gettempdir())):
        try:
            rescued = folder / name
            refuse_existing(rescued, False)
            _write_policy(rescued, pf)
        except (OSError, NopgError):
            continue
        raise NopgError(f"could not write ({why}); the fitted policy is saved as {rescued}", path)
    raise NopgError(f"could not write ({why}), nor a rescue copy anywhere", path)


def load_policy(path: str | Path, *, need_model: bool = True) -> PolicyFile:
    """Read a policy file safely (``weights_only=True``); ``NopgError`` names any problem.

    ``need_model=False`` accepts a file without the NOPG model snapshot (only the network is
    needed, e.g. to export it). Long because each way a hostile or damaged file can fail
    (not a zip, a pickle, a demonstration file, wrong version, missing or NaN arrays) gets
    its own check and one-line message, in the order a reader meets them."""
    path = Path(path)
    if not path.is_file():
        raise NopgError("no such file" if not path.exists() else "not a file", path)
    with open(path, "rb") as fh:
        if fh.read(4) != b"PK\x03\x04":  # torch.save writes a zip archive
            raise NopgError("not a readable policy file (not a torch archive)", path)
    if _is_demonstration_file(path):
        raise NopgError(
            "is a demonstration file (.npz), not a policy; fit one with: nopg fit " + str(path),
            path,
        )
    if _is_exported_file(path):
        raise NopgError(
            "is an exported controller (nopg export's output), not a policy file; give the "
            ".pt that nopg fit wrote",
            path,
        )
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as e:
        raise NopgError(f"not a readable policy file ({_clip(first_line(e), 120)})", path) from None
    except Exception as e:  # weights_only refusals raise UnpicklingError and friends
        raise NopgError(
            f"not a safe policy file: holds objects other than tensors ({type(e).__name__})", path
        ) from None
    if not isinstance(blob, dict) or "format_version" not in blob or "metadata" not in blob:
        raise NopgError("not a nopg policy file", path)
    try:
        version = int(blob["format_version"])
    except (TypeError, ValueError, RuntimeError):
        raise NopgError("not a nopg policy file (bad format_version)", path) from None
    if version != FORMAT_VERSION:
        raise NopgError(
            f"policy format version {version}, this nopg reads version {FORMAT_VERSION}", path
        )
    try:
        raw = json.loads(blob["metadata"])
        state = {k[len("state_dict.") :]: v for k, v in blob.items() if k.startswith("state_dict.")}
        model = {k[len("model.") :]: v for k, v in blob.items() if k.startswith("model.")}
        odd = [k for k, v in {**state, **model}.items() if not isinstance(v, torch.Tensor)]
        if odd or not isinstance(raw, dict):
            raise ValueError(f"{odd[0] if odd else 'metadata'} is not what a policy holds")
        if need_model:
            missing = [k for k in EVAL_FIELDS if raw.get(k) is None]
            missing += [f"model.{k}" for k in REQUIRED_MODEL if k not in model]
            if missing:
                raise NopgError(f"corrupt policy file (missing {', '.join(missing)})", path)
        meta = PolicyMetadata.from_dict(raw)
        low = np.asarray(meta.action_low, dtype=np.float64)
        high = np.asarray(meta.action_high, dtype=np.float64)
        obs_dim = meta.obs_dim
        net = PolicyNet(
            obs_dim, len(low), low, high, np.zeros(obs_dim), np.ones(obs_dim), meta.variant == "s"
        ).double()
        net.load_state_dict(state)
        pf = PolicyFile(net=net, metadata=meta, model=model)
        _check_consistent(pf, need_model)
    except (KeyError, TypeError, ValueError, RuntimeError, json.JSONDecodeError) as e:
        first = (str(e).strip().splitlines() or [""])[0]
        raise NopgError(f"corrupt policy file ({type(e).__name__}: {first[:100]})", path) from None
    bad = non_finite(pf)
    if bad is not None:
        raise NopgError(f"corrupt policy file ({bad} holds NaN or Inf)", path)
    net.eval()
    return pf


def _clip(text: str, limit: int) -> str:
    """``text`` cut to at most ``limit`` characters at a word boundary, "…" marking a cut."""
    if len(text) <= limit:
        return text
    return text[:limit].rsplit(" ", 1)[0].rstrip(" ,.;:") + " …"


def _is_exported_file(path: Path) -> bool:
    """A file ``nopg export`` wrote (TorchScript or pt2): its archive carries our metadata
    as an extra file (``export.METADATA_KEY``), which a policy file never does."""
    try:
        with zipfile.ZipFile(path) as zf:
            return any(n.endswith("/extra/nopg.json") for n in zf.namelist())
    except (OSError, zipfile.BadZipFile, ValueError):
        return False


def _is_demonstration_file(path: Path) -> bool:
    """An ``.npz`` of ours (a zip whose members are ``.npy`` arrays, one of them metadata)."""
    try:
        with zipfile.ZipFile(path) as zf:
            return "metadata.npy" in zf.namelist()
    except (OSError, zipfile.BadZipFile, ValueError):
        return False


def check_fits_task(pf: PolicyFile, task: Any, path: str | Path | None = None) -> None:
    """``NopgError`` (naming ``path``) unless the policy's observation and action widths
    are ``task``'s: a file can name one task and hold a network made for another's spaces."""
    obs, act = task.spaces()
    m = pf.metadata
    if (m.obs_dim, m.act_dim) != (obs.shape[0], act.shape[0]):
        raise NopgError(
            f"the policy maps {m.obs_dim} observation dimension(s) to {m.act_dim} action(s), "
            f"but task {task.name} has {obs.shape[0]} and {act.shape[0]}",
            path,
        )


def _check_consistent(pf: PolicyFile, need_model: bool) -> None:
    """``ValueError`` where a (hand-edited) file's metadata disagrees with its arrays.

    Long because it is a list of independent checks, one per field and array shape."""
    meta, net = pf.metadata, pf.net  # each field's type: PolicyMetadata.from_dict
    obs_dim, act_dim = meta.obs_dim, meta.act_dim
    low = np.asarray(meta.action_low, dtype=np.float64)
    high = np.asarray(meta.action_high, dtype=np.float64)
    if low.shape != (act_dim,) or high.shape != (act_dim,):
        raise ValueError(f"action bounds of {low.size}/{high.size} values, act_dim {act_dim}")
    if not (np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()):
        raise ValueError("action bounds are not finite with low < high")
    if not bool((net.obs_scale > 0).all()):
        raise ValueError("an observation scale is not positive")
    if need_model:
        m = pf.model
        n = int(m["q"].shape[0]) if m["q"].ndim == 1 else -1
        shapes = {
            "support_states": (n, obs_dim),
            "support_actions": (n, act_dim),
            "support_next_states": (n, obs_dim),
            "q": (n,),
            "mu": (n,),
            "h_s": (obs_dim,),
            "h_a": (act_dim,),
            "support_terminated": (n,),
            "mu0_states": (None, obs_dim),
        }
        for key, want in shapes.items():
            if key not in m:
                continue  # the optional ones (older files); REQUIRED_MODEL is checked above
            got = tuple(m[key].shape)
            if len(got) != len(want) or any(
                w is not None and g != w for g, w in zip(got, want, strict=True)
            ):
                raise ValueError(f"model.{key} has shape {got}, expected {want}")
        if n < 1:
            raise ValueError("the model holds no transitions")
        for key, t in m.items():  # (bandwidths included: fit refuses them beyond this too)
            if t.is_floating_point() and t.numel() and float(t.abs().max()) > MAX_MAGNITUDE:
                raise ValueError(f"model.{key} holds values beyond ±{MAX_MAGNITUDE:g}")
        for h, x in (("h_s", "support_states"), ("h_a", "support_actions")):
            reach = m[x].abs().amax(dim=0) / m[h]
            if not bool((reach <= MAX_REACH).all()):
                raise ValueError(f"model.{h} is too small for the model's states and actions")
        if not (bool((m["h_s"] > 0).all()) and bool((m["h_a"] > 0).all())):
            raise ValueError("a bandwidth is not positive")
