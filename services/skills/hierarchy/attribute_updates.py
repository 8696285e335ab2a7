"""Chapter 6's classifier over a lifetime (sections 6.4.1, 6.5.2): pretraining, the labels the
users' answers teach it, and its update between batches. The in-process experiment and the
trainer service both use these, so they learn the same classifier."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.skills.hierarchy.attribute_net import AttributeNet, AttributeNetSettings, attribute_metrics


# Where thresholds and F1 are chosen (section 6.4.3, l.1054): "initially the classifier_test subset of the
# policy_pretrain set", expanded with a fraction of the answered images. "val" (the policy_val split's
# classifier-test images) is the current protocol's and the services'.
CALIBRATION_SPLITS = ("pretrain", "val")


@dataclass
class Pretrained:
    net: AttributeNet
    validation: dict  # metrics on the calibration images, where the thresholds were chosen
    test: dict  # metrics on the test split's classifier-test pool
    losses: list[float]
    calibration: str = "val"  # the split whose classifier-test images calibrated the net


def pretrain(features: np.ndarray, labels: np.ndarray, pools: dict, settings: AttributeNetSettings,
             progress=None, calibration: str = "val") -> Pretrained:
    """Section 6.5.2's classifier pretraining phase, calibrated on `calibration`'s classifier-test images."""
    train = pools["pretrain"]["classifier-train"]
    net = AttributeNet(features.shape[1], labels.shape[1], settings)
    losses = net.fit(features[train], labels[train], progress=progress)
    validation_images = pools[calibration]["classifier-test"]
    validation = net.calibrate(features[validation_images], labels[validation_images])
    test_images = pools["test"]["classifier-test"]
    test = attribute_metrics(net.predict(features[test_images]), labels[test_images])
    return Pretrained(net, validation, test, losses, calibration)


@dataclass
class AttributeKnowledge:
    """The labels the classifier learns from: pretraining images with every label known, plus
    the users' answers; a fraction of the answered images extends the validation set."""

    labels: np.ndarray  # (objects, attributes) values where known
    known: np.ndarray  # (objects, attributes) bool
    validation: set[int]
    validation_fraction: float = 0.2

    @classmethod
    def from_pretraining(cls, labels: np.ndarray, pools: dict, validation_fraction: float = 0.2,
                         calibration: str = "val") -> "AttributeKnowledge":
        """Pretraining's labels; the validation set starts as `calibration`'s classifier-test images."""
        validation = pools[calibration]["classifier-test"]
        known = np.zeros(labels.shape, dtype=bool)
        known[pools["pretrain"]["classifier-train"]] = True
        known[validation] = True
        return cls(np.where(known, labels, 0).astype(np.int8), known, set(validation.tolist()), validation_fraction)

    def add(self, answers: list[tuple[int, int, bool]], rng: np.random.Generator) -> np.ndarray:
        """Store answers; returns the training images whose labels changed (validation ones excluded)."""
        changed = set()
        for image, attribute, value in answers:
            if not self.known[image].any() and rng.random() < self.validation_fraction:
                self.validation.add(image)
            self.labels[image, attribute] = int(value)
            self.known[image, attribute] = True
            changed.add(image)
        return np.array(sorted(changed - self.validation), dtype=int)


def update_classifier(net: AttributeNet, features: np.ndarray, knowledge: AttributeKnowledge,
                      changed: np.ndarray) -> dict:
    """One epoch over the changed images, then thresholds and F1 again on the validation set."""
    if len(changed):
        net.partial_fit(features[changed], knowledge.labels[changed], knowledge.known[changed])
    validation = np.array(sorted(knowledge.validation), dtype=int)
    return net.calibrate(features[validation], knowledge.labels[validation], knowledge.known[validation])
