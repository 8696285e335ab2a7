"""What each opal identity may do on the bus, and the zenoh access-control list made from it.

The one list of which keys every process publishes, subscribes to, queries, serves and announces
(all chapters), relative to its namespace. `zenoh_acl(ns, subjects)` renders it into the router's
`access_control` section for ONE namespace (keys `opal/<ns>/...`: an identity of one namespace
reaches no other). Only `swap` publishes on `control/**` (a Handoff); only the trainer publishes
`models/**` and serves `artifacts/**`. tests/test_acl.py checks the list against the keys the
services actually declare and publish, so it cannot drift from the code.

No zenoh import: `python -m services.runtime.acl --ns X` prints the table and the ACL.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field

from services.runtime.bus import key_matches


@dataclass(frozen=True)
class Grants:
    """Key expressions relative to `opal/<ns>/`."""

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()  # get, and receive the replies
    serve: tuple[str, ...] = ()  # queryables: receive queries, reply
    token: tuple[str, ...] = ()  # liveliness tokens it declares
    watch: tuple[str, ...] = ()  # liveliness it queries or subscribes to
    doc: str = field(default="", compare=False)

    def merged(self, other: "Grants") -> "Grants":
        return Grants(*(tuple(dict.fromkeys(getattr(self, f) + getattr(other, f)))
                        for f in ACTIONS), doc=other.doc or self.doc)


ACTIONS = ("publish", "subscribe", "query", "serve", "token", "watch")
MODEL_USERS = ("nlu", "grounding", "selection", "policy")  # fetch the trainer's artifacts of what they use


def _service(name: str, **grants) -> Grants:
    """What every Service (services/runtime/service.py) does besides its own routes: BusErrors,
    its Handoffs, its health queryable, its liveliness token (and model announcements if it uses them)."""
    base = Grants(publish=("errors",), subscribe=(f"control/{name}",), serve=(f"health/{name}/*",),
                  token=(f"alive/{name}/*",), watch=(f"alive/{name}/*",))  # a Handoff's other instance
    return base.merged(Grants(**grants))


_EDGE_PUBLISH = ("dialog/*/user", "dialog/*/outcome", "trainer/barrier", "trainer/hierarchy-reset", "actions/*")
_EDGE_SUBSCRIBE = ("dialog/*/system", "models/**", "trainer/committed/*", "errors", "actions/*/result")  # DialogClient

TABLE: dict[str, Grants] = {
    # recorder-backup joins as the recorder: the same rights, its own token, and it watches the recorder's
    "recorder": _service("recorder", subscribe=("**",), serve=("recorder/sessions/*",),
                         doc="records every key of its namespace (and its backup); tells what a session said")
    .merged(_service("recorder-backup", watch=("alive/recorder/*",))),
    "nlu": _service(
        "nlu", publish=("dialog/*/nlu",), subscribe=("dialog/*/user", "models/**"), query=("artifacts/**",),
        doc="user turns -> understandings (chapter 3 parsers from models/**)"),
    "grounding": _service(
        "grounding", publish=("dialog/*/grounding", "dialog/*/attributes", "dialog/*/command-grounding"),
        serve=("ground",),
        subscribe=("dialog/*/nlu", "models/**"), query=("artifacts/**",),
        doc="understandings -> groundings (chapters 4/5/8), attributes (6), command groundings (3)"),
    "selection": _service(
        "selection", publish=("dialog/*/candidates", "dialog/*/hierarchy", "dialog/*/command-candidates"),
        subscribe=("dialog/*/grounding", "dialog/*/attributes", "dialog/*/command-grounding", "models/**"),
        query=("artifacts/**",), doc="groundings -> candidate queries (4/5), hierarchy (6), commands (3)"),
    "policy": _service(
        "policy", publish=("dialog/*/system",),
        subscribe=("dialog/*/candidates", "dialog/*/hierarchy", "dialog/*/command-candidates", "models/**"),
        query=("artifacts/**",), doc="candidates -> system acts"),
    "trainer": _service(
        "trainer", publish=("labels", "models/*", "trainer/committed/*"),
        subscribe=("dialog/*/nlu", "dialog/*/outcome", "dialog/*/candidates", "dialog/*/system", "dialog/*/hierarchy",
                   "labels", "trainer/barrier", "trainer/hierarchy-reset", "trainer/command-reset",
                   "trainer/command-barrier"),
        query=("recorder/sessions/*",), serve=("artifacts/**",),
        doc="answers, outcomes, episodes, barriers -> labels, models, commits; the only model source"),
    "simulator": Grants(
        publish=("errors", *_EDGE_PUBLISH, "trainer/command-reset", "trainer/command-barrier"),
        subscribe=_EDGE_SUBSCRIBE, query=("health/**", "ground"), watch=("alive/**",),
        doc="simulated users and the `opal` commands (chat, demo, experiments, status, up, ground)"),
    "gateway": _service(
        "gateway", publish=(*_EDGE_PUBLISH, "gateway/answer/*", "gateway/survey/*", "gateway/abandoned/*"),
        subscribe=_EDGE_SUBSCRIBE, query=("health/**",), watch=("alive/**",),
        doc="`opal web`: people's dialogs, answers, surveys"),
    "executor": Grants(publish=("actions/*/result", "errors"), subscribe=("actions/*",), token=("alive/executor/*",),
                       doc="acts out executed command goals (a robot's action server, examples/office_executor.py)"),
    "swap": Grants(publish=("control/**",), query=("health/**",), watch=("alive/**",),
                   doc="`opal swap`: the only publisher of Handoffs"),
}
TABLE["bench"] = Grants(publish=("bench/**",), doc="benchmarks' probe messages: recorded, read by no service")
# `opal replay play`: republishes a log's messages, never a model announcement or a Handoff; and
# its delivery markers, which its second session receives (replay/play.py `Receipts`): a verbatim
# `@replay` chunk, which no `**` subscription (the recorder's) matches
REPLAY_MARKERS = "@replay/*"
TABLE["replay"] = Grants(publish=(*dict.fromkeys(
    key for name, grants in TABLE.items() for key in grants.publish
    if not key.startswith(("models/", "control/"))), REPLAY_MARKERS), subscribe=(REPLAY_MARKERS,),
    doc="`opal replay play`: logged messages (no models or Handoffs), and its own delivery markers")

IDENTITIES = tuple(TABLE)


def absolute(ns: str, relative: str) -> str:
    return f"opal/{ns}/{relative}"


def allowed(identity: str, action: str, ns: str, key: str, deployment_ns: str) -> bool:
    """Whether the ACL of deployment_ns lets identity do action on key (a concrete key, or the exact
    key expression it declares). What the router enforces, for tests and probes."""
    grants = TABLE.get(identity)
    if grants is None or ns != deployment_ns:
        return False
    return any(key_matches(absolute(ns, expr), key) or absolute(ns, expr) == key for expr in getattr(grants, action))


def _rule(rule_id: str, flows: list[str], messages: list[str], keys: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}


def zenoh_acl(ns: str, subject: str = "usernames") -> dict:
    """The router's `access_control` section for namespace ns; identities are told apart by their
    zenoh user name (subject="usernames", the default deployment) or certificate CN
    (subject="cert_common_names", deploy/tls). Anything not allowed is denied. A delivered
    publication needs the publisher's `put` ingress and the subscriber's `declare_subscriber`
    ingress + `put` egress (as seen by the router)."""
    if subject not in ("usernames", "cert_common_names"):
        raise ValueError(f"subject must be usernames or cert_common_names, not {subject!r}")
    everything = absolute(ns, "**")
    # a publisher sends only while it knows of a matching subscriber: every identity learns of the
    # namespace's subscriptions (key expressions, never data), also those on verbatim chunks `**` misses
    verbatim = sorted({absolute(ns, k) for grants in TABLE.values() for k in grants.subscribe if k.startswith("@")})
    rules = [_rule("all: learn of subscribers", ["egress"], ["declare_subscriber"], [everything, *verbatim])]
    policies = []
    for identity, grants in TABLE.items():
        keys = {action: [absolute(ns, k) for k in getattr(grants, action)] for action in ACTIONS}
        mine = []
        for suffix, flows, messages, action in (
                ("publish", ["ingress"], ["put"], "publish"),
                ("subscribe", ["ingress"], ["declare_subscriber"], "subscribe"),
                ("receive", ["egress"], ["put"], "subscribe"),
                ("query", ["ingress"], ["query"], "query"),
                ("receive replies", ["egress"], ["reply"], "query"),
                ("serve", ["ingress"], ["declare_queryable", "reply"], "serve"),
                ("receive queries", ["egress"], ["query"], "serve"),
                ("announce liveliness", ["ingress"], ["liveliness_token"], "token"),
                ("watch liveliness", ["ingress"], ["liveliness_query", "declare_liveliness_subscriber"], "watch"),
                ("receive liveliness", ["egress"], ["liveliness_token"], "watch")):
            if keys[action]:
                rules.append(_rule(f"{identity}: {suffix}", flows, messages, keys[action]))
                mine.append(f"{identity}: {suffix}")
        policies.append({"id": identity, "subjects": [identity], "rules": ["all: learn of subscribers", *mine]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [{"id": identity, subject: [identity]} for identity in TABLE], "policies": policies}


def table_text(ns: str) -> str:
    lines = []
    for identity, grants in TABLE.items():
        lines.append(f"{identity}: {grants.doc}")
        for action in ACTIONS:
            if getattr(grants, action):
                lines.append(f"  {action:9s} " + ", ".join(absolute(ns, k) for k in getattr(grants, action)))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m services.runtime.acl",
                                     description="Print what each opal identity may do in a namespace, or its zenoh ACL.")
    parser.add_argument("--ns", default="default", help="namespace (default: default)")
    parser.add_argument("--json5", action="store_true", help="print the router's access_control section instead")
    parser.add_argument("--tls", action="store_true", help="--json5: identities by certificate CN (deploy/tls)")
    args = parser.parse_args(argv)
    if args.json5:
        print(json.dumps(zenoh_acl(args.ns, "cert_common_names" if args.tls else "usernames"), indent=2))
    else:
        print(table_text(args.ns))


if __name__ == "__main__":
    main()
