"""Sizes of the largest real model artifacts (3000-object world, every word labelled)."""
import sys, tempfile, zipfile
from pathlib import Path
import numpy as np
from services.grounding.embedding_bank import EmbeddingBank
from services.grounding.attribute_net import AttributeNet
from services.grounding.classifiers import ClassifierBank, PredicateModel
from services.trainer.hierarchy_model import HierarchyModel
from services.policy.hierarchical_learned import Condition
from services.policy.hierarchical_static import StaticHierarchySettings
from services.selection.hierarchical_candidates import DescriptionHistory
from services.worlds.context import CNN_DIMS, HAPTIC_DIMS

objects, dim, words, attributes = 3000, CNN_DIMS + HAPTIC_DIMS, 500, 300
rng = np.random.default_rng(0)
features = rng.normal(size=(objects, dim)).astype(np.float32)

class Encoder:
    def encode(self, texts):
        return rng.normal(size=(len(texts), 384)).astype(np.float32)

def sizes(model):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "model.npz"
        model.save(path)
        with zipfile.ZipFile(path) as z:
            return path.stat().st_size, sum(i.file_size for i in z.infolist())

labels = {f"w{j}": {int(o): bool(rng.random() < 0.5) for o in rng.choice(objects, 40, replace=False)} for j in range(words)}
from services.grounding.embedding import EmbeddingSettings
bank = EmbeddingBank.train(labels, features, Encoder(), settings=EmbeddingSettings(epochs=1))
print("embedding bank", words, "words:", sizes(bank))
models = {f"w{j}": PredicateModel(f"w{j}", 20, 20, 0.5, rng.normal(size=dim).astype(np.float32), np.zeros(2), np.ones(2),
                                  np.arange(40)) for j in range(words)}
print("classifier bank", words, "predicates:", sizes(ClassifierBank(models, dim, {"visual": (0, CNN_DIMS), "haptic": (CNN_DIMS, dim)})))
net = AttributeNet(dim, attributes)
condition = Condition("q", "q", "q")
h = HierarchyModel(net, np.zeros(attributes), np.ones((objects, attributes), bool), DescriptionHistory.empty(attributes),
                   condition, condition.policy(StaticHierarchySettings(), 0))
print("hierarchy", attributes, "attributes:", sizes(h))
