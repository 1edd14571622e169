"""The occlusion benchmark's metrics: GOSPA matches hand-computed values; every metric of a hand-made
scene's beliefs is its definition's value."""

import math

import numpy as np
import pytest

from navsds.evaluation.occlusion_baselines import SlotBeliefs
from navsds.evaluation.occlusion_metrics import METRICS, belief_scores, gospa, metric_value
from navsds.evaluation.slot_labels import SlotLabels


def test_gospa_matches_hand_computed_values():
    # (0,0)-(0,1) assigned at 1 m; (5,0) and (10,10) are 2 m or more from everything: c/2 each
    assert gospa(np.array([[0.0, 0], [5, 0]]), np.array([[0.0, 1], [10, 10]])) == pytest.approx(3.0)
    assert gospa(np.zeros((0, 2)), np.array([[0.0, 0]])) == pytest.approx(1.0)
    assert gospa(np.zeros((0, 2)), np.zeros((0, 2))) == 0.0
    # p = 2: 1^2 for the assigned pair + c^2/2 = 2 for the extra point, square root
    assert gospa(np.array([[0.0, 0]]), np.array([[0.0, 1], [3, 0]]), p=2.0) == pytest.approx(math.sqrt(3))
    assert gospa(np.array([[0.0, 0]]), np.array([[0.5, 0]])) == pytest.approx(0.5)


def test_every_metric_of_a_hand_made_scene_is_its_definition():
    # 3 steps, 3 slots (slot 2 has no region), 2 pedestrians: pedestrian 0 (agent 7) is a target in slot 0,
    # revealed at step 2; pedestrian 1 (agent 9) was seen at step 0
    truth = type("Truth", (), {"pedestrian_index": np.array([7, 9])})()
    labels = SlotLabels(None, truth, None, valid=np.array([True, True, False]), occupied=np.array([True, False, False]),
                        slot_of=np.array([0, -1]), target=np.array([True, False]))
    p = np.array([[0.5, 0.5, 0.0], [0.95, 0.2, 0.0], [1.0, 0.1, 0.0]])
    mean = np.zeros((3, 3, 2))
    mean[:, 0] = [3.0, 4.0]  # slot 0's belief, 5 m from the target's position at step 1 (the origin)
    cov = np.broadcast_to(np.eye(2), (3, 3, 2, 2))
    beliefs = SlotBeliefs(p, mean, cov, gets={7: 0})
    positions = np.zeros((2, 3, 2))
    s = belief_scores(beliefs, labels, positions, np.ones((2, 3), bool), reveal={0: 2})
    assert set(s) == set(METRICS)
    y = np.array([1.0, 0.0])
    assert s["brier"] == (pytest.approx(np.sum((p[:, :2] - y) ** 2)), 6)
    clipped = np.clip(p[:, :2], 1e-6, 1 - 1e-6)
    assert s["log_loss"][0] == pytest.approx(-np.sum(y * np.log(clipped) + (1 - y) * np.log(1 - clipped)))
    assert s["false_alarm_mass"] == (pytest.approx(0.8), 3) and s["false_commit_slots"] == (0.0, 1)
    # the slot that gets the target commits (P > 0.9) at step 1, one step before the reveal
    assert s["commit_earliness"] == (-1.0, 1) and s["reveal_missed"] == (0.0, 1)
    assert s["reveal_error"] == (pytest.approx(5.0), 1)
    assert s["reveal_nll"][0] == pytest.approx(0.5 * 25 + np.log(2 * np.pi))
    # GOSPA per step: slot 0 counts from step 1 (P > 0.5) at 5 m from the target (c / 2 = 1 each unassigned)
    assert s["gospa"] == (pytest.approx(1.0 + 2.0 + 2.0), 3)
    assert (s["targets"], s["revealed"], s["unslotted"]) == ((1.0, 1), (1.0, 1), (0.0, 1))
    # a method with no belief before a report misses every reveal: +inf where targets were revealed
    blind = belief_scores(beliefs, labels, positions, np.ones((2, 3), bool), {0: 2}, belief_before_report=False)
    assert blind["reveal_missed"] == (1.0, 1)
    assert metric_value("reveal_error", *blind["reveal_error"], revealed=1.0) == math.inf
    assert metric_value("targets", 1.0, 1, revealed=1.0) == 1.0 and math.isnan(metric_value("brier", 0.0, 0, 0.0))
