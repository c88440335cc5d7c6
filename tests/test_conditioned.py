"""The penalty-conditioned copilot: its lambda input, deployment at a lambda, calibration."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from fake_lander import FakeLander

import iasa.evaluation as evaluation
import iasa.learning.population as population
from iasa.calibration import at_penalty, calibrate
from iasa.copilot_env import CopilotBatch, penalty_feature
from iasa.errors import ConfigError
from iasa.evaluation import CONDITIONED, evaluate_models
from iasa.interventions import CONDITIONED_FLAGS, InterventionConfig, InterventionRule
from iasa.io import write_files
from iasa.learning.config import DDQNConfig, RunConfig
from iasa.learning.learning_terms import LearningTerms, Relabel
from iasa.learning.network import StackedMLP
from iasa.learning.replay import Batch
from iasa.learning.runner import result_files
from iasa.models import Model, load_model, model_meta, observation_layout, save_model
from iasa.seeding import CALIBRATION_SEED, EVAL_SEED

RANGE = (0.01, 10.0)


def conditioned_run(seed: int = 0, steps: int = 1500, pilot: str = "noop") -> RunConfig:
    return RunConfig(
        pilot=pilot,
        intervention=InterventionConfig("penalty", penalty_range=RANGE),
        seed=seed,
        steps=steps,
        ddqn=DDQNConfig(learning_starts=100, buffer_size=2000, target_update=200),
    )


class PaysForActionZero(FakeLander):
    """Raw reward 1 when action 0 is executed, 0 otherwise (the noop pilot plays 1)."""

    def step(self, action: int) -> Any:
        obs, _, terminated, truncated, info = super().step(action)
        return obs, float(action == 0), terminated, truncated, info


def on_landers(monkeypatch: pytest.MonkeyPatch, module: Any, make_lander: Any) -> None:
    """Every CopilotBatch that ``module`` builds runs on ``make_lander()`` landers."""

    def batch(num_envs: int, *args: Any, **kwargs: Any) -> CopilotBatch:
        kwargs["landers"] = [make_lander() for _ in range(num_envs)]
        return CopilotBatch(num_envs, *args, **kwargs)

    monkeypatch.setattr(module, "CopilotBatch", batch)


def test_config_observation_and_names() -> None:
    config = InterventionConfig("penalty", penalty_range=(0.01, 10))
    assert config.conditioned and config.penalty_range == (0.01, 10.0)
    assert config.label == "penalty-0.01to10"
    assert InterventionConfig.from_dict(config.to_dict()) == config
    run = conditioned_run()
    assert run.conditioned and run.label == "noop__penalty-0.01to10__center__s0"
    assert observation_layout("center", "penalty", conditioned=True)[-1] == "log10_penalty"
    batch = CopilotBatch(2, "noop", config)
    batch.rule.set_penalty([0.1, 10.0])
    obs = batch.reset([0, 1])
    np.testing.assert_allclose(obs[:, -1], [-1.0, 1.0], rtol=1e-6)
    assert batch.observation_space.contains(obs[0])


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ((0.0, 1.0), "0 < LOW < HIGH"),
        ((1.0, 0.5), "0 < LOW < HIGH"),
        ((0.1, float("inf")), "finite"),
        ((0.1,), "two numbers"),
        ("0.1", "two numbers"),
        (("a", 1), "two numbers"),
        ((True, 2), "two numbers"),
    ],
)
def test_bad_ranges_are_refused(value: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        InterventionConfig("penalty", penalty_range=value)


def test_a_range_belongs_to_penalty_copilots_without_a_fixed_penalty() -> None:
    with pytest.raises(ConfigError, match="only penalty copilots"):
        InterventionConfig("adaptive", target_rate=0.1, penalty_range=RANGE)
    with pytest.raises(ConfigError, match="cannot be given with penalty_range"):
        InterventionConfig("penalty", penalty=0.5, penalty_range=RANGE)


def test_training_draws_lambda_per_episode_log_uniformly_from_its_own_stream() -> None:
    rule = InterventionRule(InterventionConfig("penalty", penalty_range=RANGE), 2)
    rule.sample_penalties([np.random.default_rng(0), np.random.default_rng(0)])
    draws = []
    for _ in range(400):
        rule.reset(0)
        rule.reset(1)
        draws.append(rule.penalty.copy())
    draws = np.array(draws)
    np.testing.assert_array_equal(draws[:, 0], draws[:, 1])  # same stream, same draws
    logs = np.log10(draws[:, 0])
    assert logs.min() >= -2 and logs.max() <= 1
    assert abs(logs.mean() - (-0.5)) < 0.15  # log-uniform: the mean of log10 is the middle
    assert len(np.unique(draws[:, 0])) == 400


def greedy_at(
    state: dict[str, np.ndarray], penalties: list[float], decomposed: bool = False
) -> list[int]:
    """The greedy actions on the fake lander's zero state with the pilot playing 1, at
    each lambda."""
    net = StackedMLP.from_states([state], decomposed)
    obs = np.zeros((len(penalties), 15), dtype=np.float32)
    obs[:, 8 + 1] = 1.0  # the pilot plays 1
    obs[:, -1] = penalty_feature(np.array(penalties))
    with torch.no_grad():
        return net(torch.from_numpy(obs)[None])[0].argmax(dim=1).tolist()


def test_the_network_uses_its_lambda_input(monkeypatch: pytest.MonkeyPatch) -> None:
    """Trained where intervening (action 0) pays 1 a step: at lambda 0.01 it intervenes,
    at lambda 10 it leaves the noop pilot's action."""
    on_landers(monkeypatch, population, lambda: PaysForActionZero(episode_length=20))
    result = population.train(conditioned_run(steps=3000))
    assert greedy_at(result.state, [0.01, 10.0]) == [0, 1]
    # every lambda it trained with was observed and learned with
    assert result.curve["penalty"].between(*RANGE).all()
    assert result.curve["penalty"].nunique() == len(result.curve)


def test_periodic_evaluations_fly_a_conditioned_copilot_over_its_range_not_at_the_draw() -> None:
    plain = InterventionConfig("penalty", penalty=0.5)
    conditioned = InterventionConfig("penalty", penalty_range=(0.01, 100.0))
    values = population.evaluation_penalties([plain, conditioned, None], np.array([0.5, 7, 0]), 4)
    np.testing.assert_allclose(values[4:8], [10**-1.5, 10**-0.5, 10**0.5, 10**1.5])
    assert values[:4].tolist() == [0.5] * 4 and values[8:].tolist() == [0.0] * 4
    # what an evaluation of a conditioned copilot says does not depend on the lambda its
    # training episode happens to have drawn: the checkpoint compares like with like
    loop = population.TrainingLoop([conditioned_run(steps=200), conditioned_run(1, 200)])
    loop.run([])
    tables = []
    for drawn in (0.02, 9.0):
        loop.batch.rule.penalty[:] = drawn
        tables.append(loop.evaluate(episodes=4, seed=5))
    assert tables[0].equals(tables[1])
    charged = tables[0]["return"] - tables[0]["penalised_return"]
    assert charged.ge(0).all() and charged.gt(0).any()  # it intervened, and paid for it


def test_relabelling_learns_each_transition_at_a_fresh_lambda_from_its_own_stream() -> None:

    obs = torch.zeros(2, 64, 15)
    obs[:, :, -1] = 0.5  # flown at lambda 10 ** 0.5
    sample = Batch(obs, obs[..., 0].long(), obs[..., 0], obs[..., 0], obs.clone(), obs[..., 0])
    intervention = InterventionConfig("penalty", penalty_range=RANGE, relabel=True)
    run = {s: replace(conditioned_run(s), intervention=intervention) for s in (3, 4)}
    pair = Relabel([run[3].intervention, run[4].intervention], [3, 4])
    alone = Relabel([run[4].intervention], [4])
    relabelled = pair(sample)
    features = relabelled.obs[:, :, -1]
    torch.testing.assert_close(relabelled.next_obs[:, :, -1], features)  # s and s' alike
    assert features.min() >= -2 and features.max() <= 1 and len(features.unique()) == 128
    torch.testing.assert_close(
        alone(sample._replace(obs=obs[1:], next_obs=obs[1:]))[0][:, :, -1], features[1:]
    )  # a member's draws do not depend on the others
    assert bool((sample.obs[:, :, -1] == 0.5).all())  # the replay's copy is left as flown
    torch.testing.assert_close(relabelled.obs[:, :, :-1], sample.obs[:, :, :-1])


@pytest.mark.parametrize("flag", CONDITIONED_FLAGS)
def test_a_relabelled_or_normalised_copilot_trains_in_a_population_as_alone(
    flag: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    on_landers(monkeypatch, population, lambda: PaysForActionZero(episode_length=20))
    intervention = InterventionConfig("penalty", penalty_range=RANGE, **{flag: True})
    runs = [replace(conditioned_run(seed, steps=400), intervention=intervention) for seed in (0, 1)]
    if flag != "decompose":  # a plain conditioned member beside them (as many outputs)
        runs.append(conditioned_run(2, steps=400))
    together = population.train_population(runs)
    alone = population.train(runs[1])
    for name, value in alone.state.items():
        np.testing.assert_array_equal(together[1].state[name], value)
    plain = population.train(conditioned_run(1, steps=400))
    assert any(
        v.shape != plain.state[k].shape or not np.array_equal(plain.state[k], v)
        for k, v in alone.state.items()
    )
    for name, value in population.train(runs[-1]).state.items():
        np.testing.assert_array_equal(together[-1].state[name], value)


@pytest.mark.parametrize("flag", CONDITIONED_FLAGS)
def test_a_flag_belongs_to_a_conditioned_copilot_and_off_is_the_old_name(flag: str) -> None:
    with pytest.raises(ConfigError, match=f"{flag}: True belongs to a conditioned copilot"):
        InterventionConfig("penalty", penalty=0.5, **{flag: True})
    with pytest.raises(ConfigError, match=f"{flag}: 'yes' is not allowed"):
        InterventionConfig("penalty", penalty_range=RANGE, **{flag: "yes"})
    off = InterventionConfig("penalty", penalty_range=RANGE, **{flag: False})
    assert off == InterventionConfig("penalty", penalty_range=RANGE)  # same run, same folder
    on = InterventionConfig("penalty", penalty_range=RANGE, **{flag: True})
    assert on.label.endswith(f"-{flag}") and InterventionConfig.from_dict(on.to_dict()) == on
    both = InterventionConfig("penalty", penalty_range=RANGE, relabel=True, normalise=True)
    assert both.label == "penalty-0.01to10-relabel-normalise"


def test_a_normalised_member_learns_its_reward_divided_by_one_plus_lambda() -> None:
    """Rewards and lambda of a normalised member are divided by ``1 + lambda`` (the lambda
    it observed, or the relabelled one); a plain member's are left as they are."""
    obs = torch.zeros(3, 4, 15)
    obs[:, :, -1] = torch.tensor([-2.0, 0.0, 1.0, 2.0])  # flown at 0.01, 1, 10, 100
    raw, charged = torch.full((3, 4), 5.0), torch.tensor([[1.0, 1.0, 0.0, 1.0]] * 3)
    sample = Batch(obs, raw.long(), raw, charged, obs.clone(), torch.zeros(3, 4))
    plain = InterventionConfig("penalty", penalty_range=(0.01, 100.0))
    normalised = replace(plain, normalise=True)
    both = replace(normalised, relabel=True)
    terms = LearningTerms([plain, normalised, both], [0, 1, 2])
    learned, penalty = terms(sample, np.zeros(3))
    flown = torch.tensor([0.01, 1.0, 10.0, 100.0])
    rewards = learned.raw_rewards - penalty * learned.charged
    torch.testing.assert_close(rewards[0], 5.0 - flown * charged[0])
    torch.testing.assert_close(rewards[1], (5.0 - flown * charged[1]) / (1.0 + flown))
    relabelled = torch.pow(10.0, learned.obs[2, :, -1])
    assert not torch.allclose(relabelled, flown)
    expected = (5.0 - relabelled * charged[2]) / (1.0 + relabelled)
    torch.testing.assert_close(rewards[2], expected)
    assert (sample.raw_rewards == 5.0).all()  # the replay's copy is left as flown


def test_a_normalised_network_uses_its_lambda_input(monkeypatch: pytest.MonkeyPatch) -> None:
    """As the plain one: dividing a level's rewards by ``1 + lambda`` keeps its best policy."""
    on_landers(monkeypatch, population, lambda: PaysForActionZero(episode_length=20))
    intervention = InterventionConfig("penalty", penalty_range=RANGE, normalise=True)
    result = population.train(replace(conditioned_run(steps=3000), intervention=intervention))
    assert greedy_at(result.state, [0.01, 10.0]) == [0, 1]


def test_a_decomposed_network_uses_its_lambda_input(monkeypatch: pytest.MonkeyPatch) -> None:
    """As the plain one, with the task's value and the interventions' learned apart."""
    on_landers(monkeypatch, population, lambda: PaysForActionZero(episode_length=20))
    intervention = InterventionConfig("penalty", penalty_range=RANGE, decompose=True)
    result = population.train(replace(conditioned_run(steps=3000), intervention=intervention))
    assert result.state["layers.2.weight"].shape == (64, 12)  # two heads of six
    assert greedy_at(result.state, [0.01, 10.0], decomposed=True) == [0, 1]


def test_a_mixed_population_of_one_and_two_heads_is_refused() -> None:
    intervention = InterventionConfig("penalty", penalty_range=RANGE, decompose=True)
    runs = [conditioned_run(0), replace(conditioned_run(1), intervention=intervention)]
    with pytest.raises(ConfigError, match="value heads"):
        population.train_population(runs)


def threshold_model(path: Path) -> Model:
    """A hand-made conditioned copilot on the fake lander (obs[0] = t / 100): it takes
    over (action 0) at step t iff t / 100 > log10(lambda) + 2, so an episode of 100
    steps has rate 1 - (log10 lambda + 2), near enough."""
    w0 = np.zeros((15, 1), dtype=np.float32)
    w0[0, 0], w0[14, 0] = 1000.0, -1000.0
    b0 = np.array([-2000.0], dtype=np.float32)
    w1 = np.zeros((1, 6), dtype=np.float32)
    w1[0, 0] = 1.0
    b1 = np.full(6, -1.0, dtype=np.float32)
    b1[1] = 0.5  # the noop pilot's action is kept unless the hidden unit exceeds 0.5
    state = {"layers.0.weight": w0, "layers.0.bias": b0, "layers.1.weight": w1, "layers.1.bias": b1}
    run = conditioned_run()
    return Model(path, model_meta(run, state, penalty=1.0), state)


def test_calibration_finds_the_lambda_of_a_known_rate(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    on_landers(monkeypatch, evaluation, lambda: FakeLander(episode_length=100))
    model = threshold_model(tmp_path)
    found = calibrate(model, 0.3, episodes=2)
    assert np.log10(found.penalty) == pytest.approx(-1.3, abs=0.02)
    assert found.rate == pytest.approx(0.3, abs=0.01)
    assert len(found.tried) == 18 and found.tried["penalty"].between(*RANGE).all()
    deployed = at_penalty(model, found.penalty, 0.3)
    table = evaluate_models([deployed], episodes=3).episodes
    assert table["intervention_rate"].mean() == pytest.approx(0.3, abs=0.015)
    assert (table["method"] == CONDITIONED).all()
    assert (table["parameter"] == "target_rate").all() and (table["value"] == 0.3).all()
    assert (table["penalty"] == found.penalty).all()  # the calibrated lambda is recorded
    # out of reach above: the range's low end, with the rate reached there
    assert calibrate(model, 1.0, episodes=1).penalty == RANGE[0]
    # never intervening: the least lambda at which it stops (not the range's high end)
    never = calibrate(model, 0.0, episodes=1)
    assert np.log10(never.penalty) == pytest.approx(-1.0, abs=0.05) and never.rate == 0.0


def dipping_model(path: Path) -> Model:
    """:func:`threshold_model` with a floor and a rise: it also takes over at every step
    with t < 20 and at every step once log10(lambda) > 0.5: its rate falls as
    threshold_model's plus 0.2 to a floor of 0.2 at lambda 0.1, then jumps to 1."""
    model = threshold_model(path)
    state = {name: value.copy() for name, value in model.state.items()}
    w0 = np.zeros((15, 3), dtype=np.float32)
    w0[:, :1] = state["layers.0.weight"]
    w0[14, 1] = 1000.0  # log10 lambda > 0.5
    w0[0, 2] = -1000.0  # t / 100 < 0.2
    b0 = np.array([state["layers.0.bias"][0], -500.0, 200.0], dtype=np.float32)
    w1 = np.zeros((3, 6), dtype=np.float32)
    w1[:, 0] = 1.0
    state.update({"layers.0.weight": w0, "layers.0.bias": b0, "layers.1.weight": w1})
    return Model(path, model_meta(conditioned_run(), state, penalty=1.0), state)


def test_calibration_out_of_reach_takes_the_nearest_rate_not_the_range_end(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """A rate that bottoms out and rises again at the top of the range (as conditioned
    copilots at 500k steps do): a target below its floor gets the lambda of the floor,
    refined between its grid neighbours, not the range's high end (rate 1)."""
    on_landers(monkeypatch, evaluation, lambda: FakeLander(episode_length=100))
    model = dipping_model(tmp_path)
    rates = evaluate_models([at_penalty(model, p) for p in (0.01, 0.1, 1.0, 10.0)], 1).episodes
    assert rates.groupby("penalty")["intervention_rate"].mean().tolist() == [1.0, 0.2, 0.2, 1.0]
    found = calibrate(model, 0.1, episodes=1)
    assert found.rate == 0.2 and found.tried["round"].max() == 1  # refined around the floor
    assert -1.0 <= np.log10(found.penalty) < -0.9  # the floor starts at log10 lambda -1
    deployed = evaluate_models([at_penalty(model, found.penalty, 0.1)], 2).episodes
    assert deployed["intervention_rate"].mean() == pytest.approx(0.2)
    # a reachable target is still interpolated in the first bracket where the rate falls to it
    assert np.log10(calibrate(model, 0.4, episodes=1).penalty) == pytest.approx(-1.2, abs=0.02)


def test_calibrating_several_targets_flies_each_grid_once_and_finds_the_same(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import iasa.calibration as calibration

    on_landers(monkeypatch, evaluation, lambda: FakeLander(episode_length=100))
    model = threshold_model(tmp_path)
    targets = [0.3, 0.31, 0.7, 1.0]  # 0.3 and 0.31 share a bracket; 1.0 is out of reach
    alone = [calibrate(model, target, episodes=2) for target in targets]
    flown = []
    fly = calibration._flown
    monkeypatch.setattr(
        calibration,
        "_flown",
        lambda m, *a, **k: flown.append([c.penalty for c in m]) or fly(m, *a, **k),
    )
    together = calibration.calibrate_all(model, targets, episodes=2)
    for one, other in zip(alone, together, strict=True):
        assert (one.penalty, one.rate) == (other.penalty, other.rate)
        assert one.tried.equals(other.tried)
    assert len(flown) == 3  # the whole range once, then two brackets (not 1 + 2 + 2 + 1 = 7)
    assert len({tuple(p) for p in flown}) == 3


def test_calibration_episodes_are_disjoint_from_evaluation_episodes() -> None:
    assert CALIBRATION_SEED >= EVAL_SEED + 1_000_000


def test_deploying_checks_the_model_and_the_lambda(tmp_path: Path) -> None:
    model = threshold_model(tmp_path)
    with pytest.raises(ConfigError, match=r"trained for lambda in \[0.01, 10\]"):
        at_penalty(model, 50.0)
    with pytest.raises(ConfigError, match="must be a number"):
        at_penalty(model, "1")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="--penalty LAMBDA or --target-rate"):
        evaluate_models([model], episodes=1)
    with pytest.raises(ConfigError, match=r"target_rate: 1.5"):
        calibrate(model, 1.5)
    run = RunConfig(pilot="noop", intervention=InterventionConfig("penalty", penalty=0.5))
    state = StackedMLP([14, 4, 6], [0]).member_state(0)
    plain = load_model(save_model(tmp_path / "plain", run, state, 0.5))
    with pytest.raises(ConfigError, match="is not conditioned on the penalty"):
        calibrate(plain, 0.2)
    with pytest.raises(ConfigError, match="is not conditioned on the penalty"):
        at_penalty(plain, 0.2)


def test_a_saved_conditioned_model_says_so(tmp_path: Path) -> None:
    model = threshold_model(tmp_path)
    loaded = load_model(save_model(tmp_path / "m", model.run, model.state, 1.0))
    assert loaded.conditioned and loaded.meta["penalty_range"] == [0.01, 10.0]
    assert loaded.layout[-1] == "log10_penalty"


def test_a_trained_conditioned_copilot_is_saved_at_its_ranges_middle_not_a_draw(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """Its training episodes draw lambda; its result, and so its sidecar (where the play
    dial starts), says the range's geometric middle."""
    on_landers(monkeypatch, population, lambda: PaysForActionZero(episode_length=20))
    result = population.train(conditioned_run(steps=300))
    assert result.curve["penalty"].nunique() > 1  # drawn per episode
    assert result.penalty == pytest.approx(0.1**0.5)
    write_files(tmp_path / "run", result_files(result))
    assert load_model(tmp_path / "run").penalty == pytest.approx(0.1**0.5)


def test_play_starts_at_the_calibrated_lambda_and_says_so(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from iasa.play import app

    on_landers(monkeypatch, evaluation, lambda: FakeLander(episode_length=100))
    monkeypatch.setattr(app, "CALIBRATION_EPISODES", 2)
    deployed = app.deployed_model(threshold_model(tmp_path), None, 0.3)
    assert np.log10(deployed.penalty) == pytest.approx(-1.3, abs=0.02)
    err = capsys.readouterr().err
    assert "calibrating lambda to an intervention rate of 0.3 (2 held-out episodes" in err
    assert f"lambda {deployed.penalty:.3g} (rate 0.3" in err
