"""Model files: weights in safetensors with a JSON sidecar that says what they are.

A model is a folder (or a path to its ``model.json`` / ``model.safetensors``)
holding ``model.safetensors`` and ``model.json``. The sidecar records the run
config, the observation layout, the method and its parameters, lambda, the
pilot, the package version, training steps and score. Loading checks both
files, that every weight is finite and that the model fits the environment it
is used with; problems are reported as :class:`~iasa.errors.ConfigError`
naming the file.

A continuous-action (SAC) copilot's sidecar also says ``"actions": "continuous"``
and names its outputs (``action_names``); its weights are the actor's
(``actor.layers.{k}.*``, sizes in ``network``: the last layer gives the mean then the
log-std of each action), both critics and their targets (``q1.*``, ``q2.*``,
``q1_target.*``, ``q2_target.*``, sizes in ``critic``) and ``log_alpha``. A
sidecar without ``actions`` is a discrete (Double DQN) model.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, replace
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save

from iasa import __version__
from iasa.actions import ACTION_NAMES, NUM_ACTIONS
from iasa.errors import ConfigError
from iasa.interventions import pieces_problem
from iasa.io import write_files
from iasa.learning.config import ACTION_KINDS, RunConfig
from iasa.learning.network import layer_sizes
from iasa.pilots import CLONE_KIND

FORMAT = "iasa-model"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
SIDECAR_FILE = "model.json"
STATE_NAMES = ("x", "y", "vx", "vy", "angle", "angular_velocity", "left_leg", "right_leg")
#: A continuous pilot's command as the copilot observes it, and the copilot's action.
COMMAND_NAMES = ("main", "lateral")
GATED_ACTION_NAMES = (*COMMAND_NAMES, "gate")
SAC_CRITICS = ("q1", "q2", "q1_target", "q2_target")
#: A pieced copilot's piece folders: ``piece-0``, ``piece-1``, ...
PIECE_FOLDER = re.compile(r"^piece-(\d+)$")
#: The kind of a pilot cloned from a person's sessions (see :mod:`iasa.cloning`): a pilot
#: model on the full state whose sidecar records under ``clone`` its sessions, episode
#: counts, training settings and validation accuracy / log-likelihood.


def observation_layout(
    pad: str, method: str | None, conditioned: bool = False, actions: str = "discrete"
) -> list[str]:
    """Names of the observation entries a model of this kind reads."""
    names = list(STATE_NAMES) + (["pad_x"] if pad == "random" else [])
    if method is None or method == "pilot":
        return names
    pilot = COMMAND_NAMES if actions == "continuous" else ACTION_NAMES
    names += [f"pilot_{name}" for name in pilot]
    names += ["budget_fraction"] if method == "budget" else []
    return names + (["log10_penalty"] if conditioned else [])


@dataclass
class Model:
    """A loaded copilot or pilot."""

    path: Path
    meta: dict[str, Any]
    state: dict[str, np.ndarray]
    pieces: tuple[Model, ...] = ()  # a pieced copilot's pieces, by range (no state of its own)

    @property
    def run(self) -> RunConfig:
        return RunConfig.from_dict(self.meta["run"])

    @property
    def penalty(self) -> float:
        return float(self.meta["penalty"])

    @property
    def conditioned(self) -> bool:
        """Whether lambda is an input of this copilot (see ``penalty_range``)."""
        return self.run.conditioned

    @property
    def layout(self) -> list[str]:
        return list(self.meta["observation"])

    @property
    def name(self) -> str:
        return self.run.name

    @property
    def actions(self) -> str:
        """How it acts: ``discrete`` (six actions, Double DQN) or ``continuous`` (SAC)."""
        return str(self.meta.get("actions", "discrete"))

    @property
    def actor_state(self) -> dict[str, np.ndarray]:
        """A continuous copilot's actor weights as ``layers.{k}.*`` (a StackedMLP member)."""
        prefix = "actor."
        return {k.removeprefix(prefix): v for k, v in self.state.items() if k.startswith(prefix)}

    def piece_at(self, penalty: float) -> tuple[int, Model]:
        """A pieced copilot's piece (index, model) that flies ``penalty``: the one whose range
        holds it; where two ranges overlap, the lower piece up to the overlap's geometric
        middle (:func:`piece_cuts`; at an end two pieces share, the lower one)."""
        if not self.pieces:
            raise ValueError(f"model {self.path} is not pieced")
        for index, cut in enumerate(piece_cuts(self.pieces)):
            if penalty <= cut:
                return index, self.pieces[index]
        return len(self.pieces) - 1, self.pieces[-1]

    def check_actions(self, actions: str) -> None:
        """Raise unless the model acts in an environment whose actions are ``actions``."""
        if self.actions != actions:
            raise ConfigError(
                f"model {self.path}: a {self.actions}-action copilot cannot fly the "
                f"{actions}-action lander; use a {self.actions}-action environment "
                f"(--actions {self.actions})"
            )

    def check_fits(self, layout: list[str], actions: str = "discrete") -> None:
        """Raise unless the model acts with ``actions`` and reads exactly ``layout``."""
        self.check_actions(actions)
        if self.layout != layout:
            raise ConfigError(
                f"model {self.path}: it reads observations {self.layout}, "
                f"but the environment gives {layout}"
            )


def model_dir(path: str | Path) -> Path:
    """The folder of a model given as a folder or one of its two files."""
    path = Path(path)
    return path.parent if path.name in (WEIGHTS_FILE, SIDECAR_FILE) else path


def model_meta(
    run: RunConfig,
    state: dict[str, np.ndarray],
    penalty: float,
    score: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The sidecar of a model with these weights."""
    continuous = run.actions == "continuous"
    kind: dict[str, Any] = {}
    if continuous:
        kind = {
            "actions": "continuous",
            "action_names": list(GATED_ACTION_NAMES),
            "critic": {"sizes": layer_sizes(state, "q1."), "twins": 2},
        }
    network = {"sizes": layer_sizes(state, "actor." if continuous else ""), "activation": "relu"}
    if continuous:
        network["output"] = "mean and log-std per action; deterministic action tanh(mean)"
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "kind": "pilot" if run.intervention is None else "copilot",
        "run": run.to_dict(),
        "pilot": run.pilot,
        "pad": run.pad,
        "method": run.method,
        "parameters": {} if run.intervention is None else run.intervention.to_dict(),
        "penalty": float(penalty),
        "conditioned": run.conditioned,
        "penalty_range": (list(run.intervention.penalty_range) if run.conditioned else None),
        "observation": observation_layout(run.pad, run.method, run.conditioned, run.actions),
        "network": network,
        "training_steps": run.steps,
        "score": score or {},
        **kind,
        **(extra or {}),
    }


def model_files(meta: dict[str, Any], state: dict[str, np.ndarray]) -> dict[str, bytes]:
    """The two files of a model, as bytes (weights first: the sidecar marks completion)."""
    tensors = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in state.items()}
    text = json.dumps(meta, indent=2, sort_keys=True) + "\n"
    return {WEIGHTS_FILE: save(tensors), SIDECAR_FILE: text.encode()}


def save_model(
    folder: str | Path,
    run: RunConfig,
    state: dict[str, np.ndarray],
    penalty: float,
    score: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write weights then sidecar atomically (the sidecar marks a complete model; see
    :func:`iasa.io.write_files`)."""
    return write_files(folder, model_files(model_meta(run, state, penalty, score, extra), state))


def load_model(path: str | Path) -> Model:
    """Load and check a model; every problem is a :class:`ConfigError` naming the file."""
    folder = model_dir(path)
    sidecar, weights = folder / SIDECAR_FILE, folder / WEIGHTS_FILE
    if not folder.exists():
        raise ConfigError(f"model {folder}: no such file or folder")
    if not sidecar.is_file():
        raise ConfigError(f"model {folder}: {sidecar.name} is missing (not a finished model?)")
    try:
        meta = json.loads(sidecar.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"model {sidecar}: not valid JSON ({error})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ConfigError(f"model {sidecar}: not an iasa model file")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ConfigError(
            f"model {sidecar}: format version {meta.get('format_version')!r}, "
            f"this iasa reads {FORMAT_VERSION}"
        )
    if "pieces" in meta:
        return _load_pieced(folder, meta)
    if not weights.is_file():
        raise ConfigError(f"model {folder}: {weights.name} is missing (not a finished model?)")
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as error:
        raise ConfigError(f"model {weights}: cannot read the weights ({error})") from None
    model = Model(folder, meta, state)
    _check_consistent(model)
    return model


def _check_consistent(model: Model) -> None:
    where = f"model {model.path}"
    try:
        model.run  # noqa: B018 - validates the recorded config
        sizes = [int(size) for size in model.meta["network"]["sizes"]]
        layout = list(model.meta["observation"])
        pad, method = model.meta["pad"], model.meta["method"]
        float(model.meta["penalty"])
    except ConfigError as error:
        raise ConfigError(f"{where}: the recorded run is not valid ({error})") from None
    except (KeyError, TypeError, ValueError) as error:
        raise ConfigError(f"{where}: sidecar lacks or garbles {error}") from None
    actions = model.meta.get("actions", "discrete")
    if actions not in ACTION_KINDS or actions != model.run.actions:
        raise ConfigError(f"{where}: actions {actions!r} do not match its run")
    if actions == "continuous":
        _check_continuous(model, sizes, layout)
        return
    expected = _mlp_shapes(sizes)
    found = {k: tuple(v.shape) for k, v in model.state.items()}
    if found != expected:
        raise ConfigError(
            f"{where}: weights {found} do not match the network {sizes} in the sidecar"
        )
    _check_finite(model)
    outputs = model.run.value_heads * NUM_ACTIONS  # two heads: a decomposed copilot
    if len(sizes) < 2 or sizes[0] != len(layout) or sizes[-1] != outputs:
        heads = " (two value heads)" if model.run.value_heads == 2 else ""
        raise ConfigError(
            f"{where}: network {sizes} does not fit {len(layout)} inputs and {NUM_ACTIONS} "
            f"actions{heads}"
        )
    if layout != observation_layout(pad, method, model.run.conditioned):
        raise ConfigError(f"{where}: observation layout does not match its pad/method")


def _mlp_shapes(sizes: list[int], prefix: str = "") -> dict[str, tuple[int, ...]]:
    """The weight shapes of an MLP of these layer sizes (as :func:`layer_sizes` reads them)."""
    expected: dict[str, tuple[int, ...]] = {}
    for k in range(len(sizes) - 1):
        expected[f"{prefix}layers.{k}.weight"] = (sizes[k], sizes[k + 1])
        expected[f"{prefix}layers.{k}.bias"] = (sizes[k + 1],)
    return expected


def _check_finite(model: Model) -> None:
    for name in sorted(model.state):
        bad = int(np.count_nonzero(~np.isfinite(model.state[name])))
        if bad:
            raise ConfigError(
                f"model {model.path / WEIGHTS_FILE}: tensor {name} holds {bad} NaN or infinite "
                "value(s), so it cannot be used; delete its folder and train it again (with a "
                "lower --learning-rate if its training diverged)"
            )


def _check_continuous(model: Model, sizes: list[int], layout: list[str]) -> None:
    """A SAC copilot: actor, twin critics and targets, temperature, as the sidecar says."""
    where = f"model {model.path}"
    run = model.run
    try:
        critic = [int(size) for size in model.meta["critic"]["sizes"]]
    except (KeyError, TypeError, ValueError) as error:
        raise ConfigError(f"{where}: sidecar lacks or garbles {error}") from None
    outputs, inputs = len(GATED_ACTION_NAMES), len(layout)
    hidden = list(run.sac.hidden)
    if sizes != [inputs, *hidden, 2 * outputs] or critic != [inputs + outputs, *hidden, 1]:
        raise ConfigError(
            f"{where}: actor {sizes} and critics {critic} do not fit {inputs} inputs, "
            f"hidden {hidden} and {outputs} actions"
        )
    expected = _mlp_shapes(sizes, "actor.")
    for name in SAC_CRITICS:
        expected.update(_mlp_shapes(critic, f"{name}."))
    expected["log_alpha"] = (1,)
    found = {k: tuple(v.shape) for k, v in model.state.items()}
    wrong = sorted(k for k in expected.keys() | found.keys() if expected.get(k) != found.get(k))
    if wrong:
        more = " ..." if len(wrong) > 3 else ""
        raise ConfigError(
            f"{where}: weights {', '.join(wrong[:3])}{more} do not match the actor {sizes} "
            f"and critics {critic} in the sidecar"
        )
    _check_finite(model)
    if layout != observation_layout(run.pad, run.method, run.conditioned, "continuous"):
        raise ConfigError(f"{where}: observation layout does not match its pad/method")


def piece_cuts(pieces: tuple[Model, ...] | list[Model]) -> list[float]:
    """Where a pieced copilot's lambda passes from each piece to the next (pieces in range
    order): the geometric middle of the two ranges' overlap, their common end if they
    only adjoin."""
    return [
        math.sqrt(lower.run.intervention.penalty_range[1] * upper.run.intervention.penalty_range[0])
        for lower, upper in pairwise(pieces)
    ]


def pieced_meta(pieces: list[Model]) -> dict[str, Any]:
    """The sidecar of a copilot made of ``pieces``: conditioned copilots alike in all but
    their lambda ranges, which must adjoin or overlap, with no gap and none inside another
    (in any order given; listed low to high)."""
    if len(pieces) < 2:
        raise ConfigError(f"pieces: {len(pieces)} given; a pieced copilot needs two or more")
    for piece in pieces:
        if piece.pieces or not piece.conditioned:
            what = "pieced itself" if piece.pieces else "not conditioned on the penalty"
            raise ConfigError(
                f"pieces: model {piece.path} is {what}; each piece must be a copilot "
                "trained with --penalty-range LOW,HIGH"
            )
    ordered = _by_range(pieces)
    first = ordered[0]
    for lower, upper in pairwise(ordered):
        ranges = lower.run.intervention.penalty_range, upper.run.intervention.penalty_range
        problem = pieces_problem(*ranges)
        if problem:
            (low, top), (bottom, high) = ranges
            raise ConfigError(
                f"pieces: the ranges of {lower.path} ({low:g}-{top:g}) and {upper.path} "
                f"({bottom:g}-{high:g}) {problem}"
            )
    whole = (first.run.intervention.penalty_range[0], ordered[-1].run.intervention.penalty_range[1])
    run = replace(first.run, intervention=replace(first.run.intervention, penalty_range=whole))
    for piece in ordered[1:]:
        as_whole = replace(piece.run.intervention, penalty_range=whole)
        if replace(piece.run, intervention=as_whole) != run:
            raise ConfigError(
                f"pieces: {piece.path} was not trained like {first.path} (pilot, pad, seed, "
                "steps and settings must match; only the lambda range differs)"
            )
    meta = {
        **{k: v for k, v in first.meta.items() if k not in ("online", "clone", "deployed")},
        **model_meta(run, first.state, run.intervention.parameter),
        "network": first.meta["network"],
        "training_steps": sum(int(p.meta["training_steps"]) for p in ordered),
        "score": {},
    }
    meta["pieces"] = [
        {"folder": f"piece-{k}", "penalty_range": list(p.run.intervention.penalty_range)}
        for k, p in enumerate(ordered)
    ]
    return meta


def _by_range(pieces: list[Model]) -> list[Model]:
    """Pieces in the order of their ranges (the order a pieced copilot lists them in)."""
    return sorted(pieces, key=lambda m: m.run.intervention.penalty_range[0])


def save_pieced(folder: str | Path, pieces: list[Model]) -> Path:
    """Write a pieced copilot (:func:`pieced_meta`): each piece's model into its
    ``piece-k`` folder, then the sidecar, which marks the whole complete."""
    meta = pieced_meta(pieces)
    ordered = _by_range(pieces)
    folder = Path(folder)
    (folder / SIDECAR_FILE).unlink(missing_ok=True)  # a kill part-way: an unfinished folder
    for entry, piece in zip(meta["pieces"], ordered, strict=True):
        write_files(folder / entry["folder"], model_files(piece.meta, piece.state))
    text = json.dumps(meta, indent=2, sort_keys=True) + "\n"
    return write_files(folder, {SIDECAR_FILE: text.encode()})


def _load_pieced(folder: Path, meta: dict[str, Any]) -> Model:
    """A pieced copilot: each piece loaded and checked, and the sidecar checked against them."""
    entries = meta["pieces"]
    if not isinstance(entries, list) or not all(
        isinstance(e, dict) and PIECE_FOLDER.match(str(e.get("folder", ""))) for e in entries
    ):
        raise ConfigError(f"model {folder / SIDECAR_FILE}: its pieces are garbled")
    pieces = [load_model(folder / entry["folder"]) for entry in entries]
    expected = pieced_meta(pieces)
    for key in ("run", "pieces", "observation"):
        if expected[key] != meta.get(key):
            raise ConfigError(f"model {folder / SIDECAR_FILE}: its {key} do not match its pieces")
    return Model(folder, meta, {}, tuple(pieces))


def load_clone(path: str | Path) -> Model:
    """Load a cloned pilot; any other model (or none) is a one-line :class:`ConfigError`."""
    model = load_model(path)
    kind = model.meta.get("kind")
    if kind != CLONE_KIND:
        raise ConfigError(
            f"model {model.path}: a {kind} model, not a pilot cloned from sessions "
            "(make one with iasa train-pilot --from-sessions)"
        )
    if model.meta.get("method") != "pilot" or not isinstance(model.meta.get("clone"), dict):
        raise ConfigError(f"model {model.path}: sidecar lacks the clone's provenance")
    return model
