"""The slot labels: every occupied slot is valid and holds exactly one target, and the occupancy rate
is the count of matched slots under a uniform prior."""

import numpy as np

from navsds.datasets.synthetic import SyntheticConfig, generate_scene
from navsds.evaluation.experiments.occlusion_benchmark import default_model
from navsds.evaluation.slot_labels import GATE, mahalanobis2, occupancy_rate, slot_labels


def test_the_occupancy_rate_counts_matched_slots_with_a_uniform_prior():
    model = default_model()
    no_pedestrians = generate_scene(2, 0, SyntheticConfig(pedestrians=0, hidden_pedestrians=0))
    scenes = [generate_scene(0, 0), generate_scene(1, 0), no_pedestrians]
    labels = [slot_labels(s, model) for s in scenes[:2]]
    occupied = sum(int(lab.occupied.sum()) for lab in labels)
    slots = sum(int(lab.valid.sum()) for lab in labels)
    assert occupied > 0 and slots > occupied
    # every occupied slot is valid and holds exactly one target, within the gate of its prior
    for scene, lab in zip(scenes, labels, strict=False):
        assert not (lab.occupied & ~lab.valid).any()
        assert sorted(lab.slot_of[lab.slot_of >= 0]) == sorted(np.flatnonzero(lab.occupied))
        assert lab.target[lab.slot_of >= 0].all()
        mean, cov = np.asarray(lab.prior.mean)[:, :2], np.asarray(lab.prior.cov)[:, :2, :2]
        for i in np.flatnonzero(lab.slot_of >= 0):
            x = scene.tracks.positions[lab.truth.pedestrian_index[i], 0]
            assert mahalanobis2(x, mean, cov)[lab.slot_of[i]] <= GATE
    assert occupancy_rate(scenes, model) == ((occupied + 1) / (slots + 2), occupied, slots)
