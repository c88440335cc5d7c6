"""Pilots cloned from a person: a small classifier over the six actions, trained on the
(observation, pilot action) pairs of the solo episodes recorded by ``iasa play``.

The classifier is an MLP on the full state (the observation the person saw,
:func:`iasa.play.session.state_fields`) trained with cross-entropy. Episodes,
not steps, are split into training and validation (steps of one episode are
far from independent); training stops when the validation log-likelihood has
not improved for ``patience`` epochs and keeps the best epoch's weights.
Everything random (initial weights, split, batch order) derives from the seed.

A clone is saved like any model (:func:`iasa.models.save_model`, ``kind="clone"``,
its provenance under ``clone`` in the sidecar) and flown as the pilot
``bc:PATH`` (:class:`iasa.clone_pilot.ClonePilot`): each step it draws its action from the
classifier's probabilities with the pilot's own generator, so it is as
variable as the person it copies and reproducible from the episode seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from iasa.actions import ACTION_NAMES, NUM_ACTIONS
from iasa.clone_pilot import log_probabilities
from iasa.errors import ConfigError, check_range, check_whole
from iasa.learning.network import StackedMLP
from iasa.seeding import member_rng

FIDELITY_FILE = "fidelity.csv"


@dataclass(frozen=True)
class Demonstrations:
    """The person's finished episodes: one row per step, and where they came from."""

    observations: np.ndarray  # [N, obs] float32: the state seen before acting
    actions: np.ndarray  # [N] int64: the person's action (their keys)
    episode: np.ndarray  # [N] int64: the row of ``episodes`` each step belongs to
    episodes: pd.DataFrame  # the session episode table's rows, in order
    pad: str
    max_episode_steps: int
    sessions: list[dict[str, Any]]  # per session: path, episodes used, left out
    assisted: np.ndarray  # [episodes] bool: flown with a copilot (the person's keys recorded)

    @property
    def episode_count(self) -> int:
        return len(self.episodes)

    def solo(self) -> Demonstrations:
        """Only the episodes the person flew alone (renumbered in order)."""
        keep = ~self.assisted
        rows = keep[self.episode]
        renumbered = np.cumsum(keep) - 1
        return replace(
            self,
            observations=self.observations[rows],
            actions=self.actions[rows],
            episode=renumbered[self.episode[rows]],
            episodes=self.episodes[keep].reset_index(drop=True),
            assisted=self.assisted[keep],
        )


def _session_tables(folder: str | Path) -> tuple[dict, pd.DataFrame, pd.DataFrame]:
    """A session's metadata, episodes and steps, from a session folder or from a Minari
    dataset exported from one (``iasa export``)."""
    from iasa.export import dataset_session, is_dataset
    from iasa.play.session import load_session, read_meta

    if is_dataset(folder):
        return dataset_session(folder)
    return (read_meta(folder), *load_session(folder))


def session_demonstrations(folders: Sequence[str | Path], assisted: bool = False) -> Demonstrations:
    """The finished solo episodes of sessions, each folder a session or a Minari dataset
    exported from one; with ``assisted`` also the finished assisted episodes, whose
    pilot actions are the person's own keys at every step while a copilot flew with
    them (the states a copilot leads them into, which solo flight may never reach: the
    data of a DAgger round). Restarted and quit episodes are left out.

    The sessions must share a pad and an episode step limit (the clone flies that
    environment).
    """
    from iasa.play.session import require_discrete, state_fields

    if not folders:
        raise ConfigError("from-sessions: give at least one session folder")
    episode_tables, step_tables, provenance, settings = [], [], [], set()
    conditions = ["solo", "assisted"] if assisted else ["solo"]
    for folder in folders:
        meta, episodes, steps = _session_tables(folder)
        require_discrete(meta, folder, "from-sessions")  # a clone acts with six actions
        chosen = episodes["condition"].isin(conditions)
        used = episodes[chosen & ~episodes["partial"]]
        settings.add((meta["pad"], int(meta["max_episode_steps"])))
        path = str(Path(folder).resolve())
        provenance.append(
            {
                "session": path,
                "solo_episodes": int((used["condition"] == "solo").sum()),
                "assisted_episodes": int((used["condition"] == "assisted").sum()),
                "left_out": {
                    "assisted": int((~chosen).sum()),
                    "partial": int((chosen & episodes["partial"]).sum()),
                },
            }
        )
        keep = steps["condition"].isin(conditions) & ~steps["partial"]
        episode_tables.append(used.assign(session_path=path))
        step_tables.append(steps[keep].assign(session_path=path))
    if len(settings) > 1:
        raise ConfigError(
            f"from-sessions: the sessions differ in (pad, max episode steps): {sorted(settings)}"
        )
    pad, max_steps = settings.pop()
    episodes = pd.concat(episode_tables, ignore_index=True)
    steps = pd.concat(step_tables, ignore_index=True)
    if len(episodes) < 2:
        which = "solo or assisted" if assisted else "solo"
        raise ConfigError(
            f"from-sessions: {len(episodes)} finished {which} episode(s) in "
            f"{', '.join(map(str, folders))}; a clone needs at least 2 (one to train on, "
            "one to validate)"
        )
    keys = pd.MultiIndex.from_frame(episodes[["session_path", "episode"]])
    episode_of = keys.get_indexer(pd.MultiIndex.from_frame(steps[["session_path", "episode"]]))
    return Demonstrations(
        observations=steps[list(state_fields(pad))].to_numpy(np.float32),
        actions=steps["pilot_action"].to_numpy(np.int64),
        episode=episode_of.astype(np.int64),
        episodes=episodes,
        pad=pad,
        max_episode_steps=max_steps,
        sessions=provenance,
        assisted=(episodes["condition"] == "assisted").to_numpy(),
    )


# -- training -----------------------------------------------------------------------------
@dataclass(frozen=True)
class CloneConfig:
    """How a clone is trained, validated at construction."""

    hidden: tuple[int, ...] = (64, 64)  # hidden layer sizes of the MLP
    learning_rate: float = 3e-3  # Adam
    batch_size: int = 256
    max_epochs: int = 300
    patience: int = 15  # epochs without a better validation log-likelihood before stopping
    validation_fraction: float = 0.2  # of the episodes (at least one)
    seed: int = 0  # initial weights and batch order
    split_seed: int = 0  # which episodes are held out (fixed across seeds: a fair comparison)

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(self.hidden))
        for size in self.hidden:
            check_whole("hidden", size, 1)
        check_range("learning_rate", self.learning_rate, 0.0, 1.0)
        for name in ("batch_size", "max_epochs", "patience"):
            check_whole(name, getattr(self, name), 1)
        check_range("validation_fraction", self.validation_fraction, 0.0, 0.9)
        check_whole("seed", self.seed, 0)
        check_whole("split_seed", self.split_seed, 0)


@dataclass
class CloneResult:
    """A trained clone: its weights and how well it predicts the held-out episodes."""

    state: dict[str, np.ndarray]
    metrics: dict[str, float]  # validation_accuracy, validation_log_likelihood, ...
    validation_episodes: list[int]  # rows of the demonstrations' episode table
    config: CloneConfig


def validation_episodes(count: int, fraction: float, seed: int) -> np.ndarray:
    """Which of ``count`` episodes are held out: ``round(fraction * count)``, at least one and
    at most ``count - 1``, drawn from the seed."""
    held_out = min(count - 1, max(1, round(fraction * count)))
    chosen = member_rng(seed, "clone-split").permutation(count)[:held_out]
    return np.sort(chosen)


def standardisation(observations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-input mean and scale (the standard deviation; 1 for a constant input)."""
    mean = observations.mean(axis=0)
    std = observations.std(axis=0)
    return mean.astype(np.float32), np.where(std > 1e-6, std, 1.0).astype(np.float32)


def fold_standardisation(
    state: dict[str, np.ndarray], mean: np.ndarray, scale: np.ndarray
) -> dict[str, np.ndarray]:
    """Weights trained on ``(x - mean) / scale`` rewritten to read ``x`` itself, so a clone
    is a plain network of the model format."""
    weight = state["layers.0.weight"].astype(np.float64)  # [in, out]
    folded = dict(state)
    folded["layers.0.weight"] = (weight / scale[:, None]).astype(np.float32)
    bias = state["layers.0.bias"] - (mean / scale).astype(np.float64) @ weight
    folded["layers.0.bias"] = bias.astype(np.float32)
    return folded


def _scores(network: StackedMLP, observations: np.ndarray, actions: np.ndarray) -> dict:
    with torch.no_grad():
        log_p = log_probabilities(network, observations)
    chosen = log_p[torch.arange(len(actions)), torch.from_numpy(actions)]
    return {
        "accuracy": float((log_p.argmax(dim=1).numpy() == actions).mean()),
        "log_likelihood": float(chosen.mean()),  # nats per step
    }


def train_clone(demos: Demonstrations, config: CloneConfig | None = None) -> CloneResult:
    """Fit the classifier with early stopping on the held-out episodes' log-likelihood."""
    config = config or CloneConfig()
    torch.set_num_threads(1)  # a tiny network: threads cost more than they give (as in training)
    count, fraction = demos.episode_count, config.validation_fraction
    held_out = validation_episodes(count, fraction, config.split_seed)
    is_validation = np.isin(demos.episode, held_out)
    train_x, train_y = demos.observations[~is_validation], demos.actions[~is_validation]
    val_x, val_y = demos.observations[is_validation], demos.actions[is_validation]
    sizes = [demos.observations.shape[1], *config.hidden, NUM_ACTIONS]
    network = StackedMLP(sizes, [config.seed])
    optimiser = torch.optim.Adam(network.parameters(), lr=config.learning_rate)
    order_rng = member_rng(config.seed, "clone-batches")
    mean, scale = standardisation(train_x)
    inputs, targets = torch.from_numpy((train_x - mean) / scale), torch.from_numpy(train_y)
    val_x = (val_x - mean) / scale
    best = {"log_likelihood": -np.inf}
    best_state, best_epoch, updates = network.member_state(0), 0, 0
    for epoch in range(1, config.max_epochs + 1):
        order = torch.from_numpy(order_rng.permutation(len(train_y)))
        for batch in order.split(config.batch_size):
            log_p = log_probabilities(network, inputs[batch])
            loss = -log_p.gather(1, targets[batch, None]).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            updates += 1
        score = _scores(network, val_x, val_y)
        if score["log_likelihood"] > best["log_likelihood"]:
            best, best_state, best_epoch = score, network.member_state(0), epoch
        elif epoch - best_epoch >= config.patience:
            break
    network.load_member_state(0, best_state)
    train_score = _scores(network, inputs.numpy(), train_y)
    shares = np.bincount(val_y, minlength=NUM_ACTIONS) / len(val_y)
    metrics = {
        "validation_accuracy": best["accuracy"],
        "validation_log_likelihood": best["log_likelihood"],
        "train_accuracy": train_score["accuracy"],
        "train_log_likelihood": train_score["log_likelihood"],
        "majority_accuracy": float(shares.max()),  # always guessing the commonest action
        "uniform_log_likelihood": float(np.log(1 / NUM_ACTIONS)),
        "best_epoch": best_epoch,
        "epochs": epoch,
        "updates": updates,
        "train_steps": len(train_y),
        "validation_steps": len(val_y),
    }
    return CloneResult(
        fold_standardisation(best_state, mean, scale), metrics, held_out.tolist(), config
    )


def best_clone(
    demos: Demonstrations, config: CloneConfig, seeds: Sequence[int]
) -> tuple[CloneResult, list[CloneResult]]:
    """One clone per seed (same held-out episodes); the best validation log-likelihood wins."""
    results = [train_clone(demos, replace(config, seed=seed)) for seed in seeds]
    best = max(results, key=lambda r: r.metrics["validation_log_likelihood"])
    return best, results


def save_clone(
    folder: str | Path, demos: Demonstrations, result: CloneResult, command: str = ""
) -> Path:
    """Save the clone as a model (``kind="clone"``) recording its sessions and scores."""
    from iasa.learning.config import RunConfig
    from iasa.models import save_model
    from iasa.pilots import CLONE_KIND

    run = RunConfig(
        pilot=None,
        intervention=None,
        seed=result.config.seed,
        steps=max(1, int(result.metrics["updates"])),
        pad=demos.pad,
    )
    provenance = {
        "sessions": demos.sessions,
        "episodes": demos.episode_count,
        "steps": len(demos.actions),
        "assisted_episodes": int(demos.assisted.sum()),
        "validation_episodes": len(result.validation_episodes),
        "max_episode_steps": demos.max_episode_steps,
        "training": {**asdict(result.config), "hidden": list(result.config.hidden)},
        "metrics": result.metrics,
        "command": command,
    }
    score = {k: result.metrics[k] for k in ("validation_accuracy", "validation_log_likelihood")}
    return save_model(
        folder, run, result.state, 0.0, score, {"kind": CLONE_KIND, "clone": provenance}
    )


# -- fidelity -----------------------------------------------------------------------------
def action_shares(actions: np.ndarray) -> dict[str, float]:
    """The share of steps taking each action, as columns ``action_{name}``."""
    counts = np.bincount(np.asarray(actions, dtype=np.int64), minlength=NUM_ACTIONS)
    return {
        f"action_{n}": float(c / max(1, counts.sum()))
        for n, c in zip(ACTION_NAMES, counts, strict=True)
    }


def fidelity(demos: Demonstrations, spec: str, envs: int = 8) -> pd.DataFrame:
    """The person's recorded solo episodes beside the clone ``spec`` flying the same episode
    seeds: one row each with return, outcome rates, steps and action shares (assisted
    episodes are left out: their returns are the copilot's as much as the person's)."""
    demos = demos.solo()
    if not demos.episode_count:
        raise ConfigError("fidelity: no solo episode to compare the clone with")
    from iasa.copilot_env import CopilotBatch
    from iasa.interventions import InterventionConfig
    from iasa.rollout import pilot_alone, run_episodes, summarize

    seeds = np.unique(demos.episodes["episode_seed"].to_numpy(np.int64))
    runs = np.split(seeds, np.flatnonzero(np.diff(seeds) != 1) + 1)  # consecutive seeds
    episode_tables, actions = [], []
    for run in runs:
        batch = CopilotBatch(
            min(envs, len(run)),
            spec,
            InterventionConfig.pilot_alone(),
            pad=demos.pad,
            adapt_penalty=False,
            max_episode_steps=demos.max_episode_steps,
        )
        result = run_episodes(batch, pilot_alone, len(run), int(run[0]), record_steps=True)
        episode_tables.append(result.episodes)
        actions.append(result.steps["pilot_action"].to_numpy())
    flown = pd.concat(episode_tables, ignore_index=True)
    rows = [
        {"pilot": "person", **summarize(demos.episodes), **action_shares(demos.actions)},
        {"pilot": spec, **summarize(flown), **action_shares(np.concatenate(actions))},
    ]
    table = pd.DataFrame(rows).drop(columns=["penalised_return", "intervention_rate"])
    return table.assign(episodes=table["episodes"].astype(int))
