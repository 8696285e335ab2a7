"""The table of what each identity may do (services/runtime/acl.py) against what the code does.

The services are started on an in-memory bus that records every declaration per identity, so a
new subscription, queryable or token that the table does not grant fails here (and would be
denied by the router). Publications of whole dialogs of every chapter are checked against the
table over real processes in tests/test_bus_auth.py.
"""
from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from schemas.messages import MESSAGES, QUERIES
from services.runtime.acl import IDENTITIES, TABLE, allowed, table_text, zenoh_acl
from services.runtime.bus import Bus, InMemoryBus
from services.runtime.settings import Settings


class RecordingBus(Bus):
    """Forwards to a shared InMemoryBus, noting what its identity declares."""

    def __init__(self, shared: InMemoryBus, seen: list):
        self.shared, self.seen = shared, seen

    def publish(self, key, payload, reliable=True):
        self.seen.append(("publish", key))
        self.shared.publish(key, payload, reliable)

    def subscribe(self, key_expr, handler):
        self.seen.append(("subscribe", key_expr))
        return self.shared.subscribe(key_expr, handler)

    def declare_queryable(self, key, handler):
        self.seen.append(("serve", key))
        return self.shared.declare_queryable(key, handler)

    def query(self, key_expr, payload=b"", timeout=2.0):
        self.seen.append(("query", key_expr))
        return self.shared.query(key_expr, payload, timeout)

    def declare_liveliness(self, key):
        self.seen.append(("token", key))
        return self.shared.declare_liveliness(key)

    def alive(self, key_expr, timeout=2.0):
        self.seen.append(("watch", key_expr))
        return self.shared.alive(key_expr, timeout)

    def subscribe_liveliness(self, key_expr, handler):
        self.seen.append(("watch", key_expr))
        return self.shared.subscribe_liveliness(key_expr, handler)

    def has_subscribers(self, key):
        return self.shared.has_subscribers(key)

    def close(self):
        pass


@pytest.fixture(scope="module")
def declared(tmp_path_factory):
    """identity -> [(action, key expression)] each service declares when it starts (all chapters' routes)."""
    from services.runtime.registry import SERVICES, service_class
    root = tmp_path_factory.mktemp("acl")
    settings = Settings(ns="t", run_dir=root / "run", cache_dir=root / "cache", n_objects=200, extractor="handcrafted")
    shared = InMemoryBus()
    seen: dict[str, list] = {}
    services = []
    for name in SERVICES:  # recorder-backup declares as the recorder identity it joins with
        cls = service_class(name)
        service = cls(RecordingBus(shared, seen.setdefault(cls.bus_identity or name, [])), settings, instance=f"{name}-1")
        service.start()
        services.append(service)
    yield seen
    for service in services:
        service.stop()
    shared.close()


def test_every_declaration_of_every_service_is_granted(declared):
    assert set(declared) == {"recorder", "nlu", "grounding", "selection", "policy", "trainer"}
    for identity, seen in declared.items():
        assert seen, identity
        refused = [(action, key) for action, key in seen if not allowed(identity, action, "t", key, "t")]
        assert refused == [], f"{identity} declares what the ACL table does not grant"
        # and the table grants no route the service does not declare (publications aside)
        declared_exprs = {(action, key) for action, key in seen}
        for action in ("subscribe", "serve", "token"):
            for expr in getattr(TABLE[identity], action):
                assert any(a == action and allowed(identity, action, "t", key, "t") and
                           (key == f"opal/t/{expr}" or key.startswith(f"opal/t/{expr.rstrip('*')}"))
                           for a, key in declared_exprs), f"{identity} is granted {action} {expr} it never declares"


def _key_of(cls) -> str:
    """A message class's key, from its own key(ns) on a stand-in instance."""
    stand_in = SimpleNamespace(state=SimpleNamespace(session="s1"), session="s1", name="m", service="nlu")
    return cls.key(stand_in, "t")


def test_every_message_kind_has_a_publisher_and_only_the_trainer_announces_models():
    for cls in QUERIES:  # a query's request and reply: one identity serves its key, another asks
        key = _key_of(cls)
        assert [i for i in IDENTITIES if allowed(i, "serve", "t", key, "t")] == ["grounding"]
        assert "simulator" in [i for i in IDENTITIES if allowed(i, "query", "t", key, "t")]
    for cls in set(MESSAGES) - set(QUERIES):
        key = _key_of(cls)
        publishers = [i for i in IDENTITIES if allowed(i, "publish", "t", key, "t")]
        assert publishers, f"no identity may publish {cls.KIND} on {key}"
        if cls.KIND == "ModelVersion":
            assert publishers == ["trainer"]
        if cls.KIND == "Handoff":
            assert publishers == ["swap"]
    for key in ("opal/t/control/nlu", "opal/t/control/anything/else"):
        assert [i for i in IDENTITIES if allowed(i, "publish", "t", key, "t")] == ["swap"]
    assert [i for i in IDENTITIES if allowed(i, "serve", "t", "opal/t/artifacts/m/1", "t")] == ["trainer"]


def test_the_rendered_acl_names_one_namespace_and_denies_the_rest():
    acl = zenoh_acl("lab")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    keys = [key for rule in acl["rules"] for key in rule["key_exprs"]]
    assert keys and all(key.startswith("opal/lab/") for key in keys), "never opal/*/ nor another namespace"
    assert {s["id"]: s["usernames"] for s in acl["subjects"]} == {i: [i] for i in IDENTITIES}
    assert {p["id"] for p in acl["policies"]} == set(IDENTITIES)
    rules = {rule["id"]: rule for rule in acl["rules"]}
    for policy in acl["policies"]:  # every rule a policy names exists, and belongs to its identity
        for rule_id in policy["rules"]:
            assert rule_id in rules and (rule_id.startswith(policy["id"] + ":") or rule_id.startswith("all:"))
    control = [r for r in acl["rules"] if "put" in r["messages"] and "ingress" in r["flows"]
               and any("/control/" in k for k in r["key_exprs"])]
    assert [r["id"] for r in control] == ["swap: publish"]
    models = [r["id"] for r in acl["rules"] if "put" in r["messages"] and "ingress" in r["flows"]
              and any("/models/" in k for k in r["key_exprs"])]
    assert models == ["trainer: publish"]
    tls = zenoh_acl("lab", "cert_common_names")
    assert {s["id"]: s["cert_common_names"] for s in tls["subjects"]} == {i: [i] for i in IDENTITIES}
    json.dumps(acl)  # what the router inserts into its config
    assert not allowed("nlu", "publish", "other", "opal/other/dialog/s/nlu", "lab")
    assert "opal/lab/dialog/*/nlu" in table_text("lab")
