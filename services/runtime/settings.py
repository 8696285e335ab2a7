"""What every service of one deployment must agree on: each setting declared once, with its
default, its help and its group; its option is `--<name>` with dashes. The `opal` subcommands take
the groups they use (`Settings.add_arguments`), and the supervisor hands every setting to the
services it starts (`to_argv`)."""
from __future__ import annotations

import argparse
import os
import re
from dataclasses import dataclass, field, fields
from pathlib import Path

from services.worlds.specs import extractor_spec, world_spec

NAMESPACE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
GROUPS = ("ns", "bus", "skills", "run_dir", "world", "office", "trainer", "grounding", "recorder")
SKILLS = ("objects", "commands", "hierarchy")  # services/skills: the dialog kinds
DEPLOYMENT = ("ns", "bus")  # which deployment, and how to reach its router
EDGE = (*DEPLOYMENT, "world", "office")  # what `opal chat` and `opal web` take
UNSET = object()


def namespace(text: str) -> str:
    """--ns (and $OPAL_NS): one Zenoh key chunk that is also a file name (the registry, runs/<ns>);
    anything else is refused by argparse in one line, before a folder is made or a router refuses it."""
    if not NAMESPACE.fullmatch(text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a namespace: use letters, digits, '.', '_' and '-' "
                                         f"(at most 64, starting with a letter or digit)")
    return text


def skill_list(text: str) -> str:
    """--skills: comma-separated dialog kinds, each known; refused by argparse in one line otherwise."""
    kinds = [kind.strip() for kind in text.split(",") if kind.strip()]
    unknown = [kind for kind in kinds if kind not in SKILLS]
    if unknown or not kinds:
        raise argparse.ArgumentTypeError(f"{text!r}: skills are a comma-separated list of {', '.join(SKILLS)}")
    return ",".join(dict.fromkeys(kinds))


def setting(group: str, default, help: str, type=str, choices=None, option_default=UNSET):
    """A field of Settings, in its group; `option_default`: its option's default when that is not the
    field's (a callable is called when the option is added)."""
    metadata = {"group": group, "help": help, "type": type, "choices": choices}
    if option_default is not UNSET:
        metadata["option_default"] = option_default
    return field(default=default, metadata=metadata)


@dataclass
class Settings:
    """What every service of one deployment must agree on."""

    ns: str = setting("ns", "default", "key namespace (default: default)", type=namespace,
                      option_default=lambda: os.environ.get("OPAL_NS", "default"))
    config: str | None = setting("bus", None, "zenoh json5 config (default: deploy/local.json5)")
    endpoint: str | None = setting("bus", None, "zenoh endpoint replacing the config's, e.g. tcp/127.0.0.1:7447")
    # models, labels, logs; the option's default (None) stands for runs/<ns> (from_args)
    skills: str = setting("skills", ",".join(SKILLS), "the dialog kinds the services serve, comma-separated "
                                                     "(objects: chapters 4-5, commands: 3, hierarchy: 6-7); a "
                                                     "dialog of another kind is refused with a BusError "
                                                     "(default: all)", type=skill_list)
    run_dir: Path = setting("run_dir", Path("runs/default"), "models, labels and MCAP logs (default: runs/<ns>)",
                            type=Path, option_default=None)
    cache_dir: Path = setting("world", Path("runs/cache"), "feature cache (default: runs/cache)", type=Path)
    world: str = setting("world", "tabletop", "tabletop, emoji, or your data: images:DIR (a folder of images), "
                                              "visual-genome:DIR, imaterialist:DIR (default: tabletop)",
                         type=world_spec)
    n_objects: int = setting("world", 3000, "objects in the world; of a folder's images, the first this many "
                                            "(default: 3000)", type=int)
    seed: int = setting("world", 0, "world seed (default: 0)", type=int)
    extractor: str = setting("world", "efficientnet", "image features: efficientnet, handcrafted, or your own as "
                                                      "package.module:function (default: efficientnet)",
                             type=extractor_spec)
    office: Path | None = setting("office", None, "command dialogs: the building, a JSON file of people, rooms and "
                                                  "items (default: the office of Figure 3.1)", type=Path)
    train_schedule: str = setting("trainer", "continuous", "trainer: retrain as labels arrive, or only at experiment "
                                                           "barriers (default: continuous)",
                                  choices=["continuous", "barrier"])
    train_min_labels: int = setting("trainer", 5, "continuous schedule: new labels that trigger a retrain "
                                                  "(default: 5)", type=int)
    train_interval_s: float = setting("trainer", 2.0, "continuous schedule: at most one retrain per agent this "
                                                      "often (default: 2)", type=float)
    grounding_backend: str = setting("grounding", "classifier",
                                     "how grounding and the trainer ground chapter 4/5 dialogs' words: one classifier "
                                     "per predicate, or one joint embedding (chapter 8; chapter 6 dialogs always use "
                                     "the attribute-net) (default: classifier)", choices=["classifier", "embedding"])
    confidence: str = setting("trainer", "kappa", "trainer: C(p) as kappa (chapter 4) or F1 (chapter 5) of "
                                                  "cross-validation (default: kappa)", choices=["kappa", "f1"])
    log_max_mb: float = setting("recorder", 512.0, "split MCAP logs at this size (default: 512)", type=float)
    log_max_s: float = setting("recorder", 3600.0, "split MCAP logs after this many seconds (default: 3600)",
                               type=float)
    min_free_mb: float = setting("recorder", 64.0, "the recorder finishes its file and pauses while the run dir's "
                                                   "disk has less free space than this, and resumes in a new file "
                                                   "when there is (default: 64)", type=float)

    @classmethod
    def add_arguments(cls, parser, groups: tuple[str, ...] = GROUPS, **options: dict) -> None:
        """The options of these groups, in the order of the fields; `options`: a field's own default
        or help on this subcommand, e.g. ns={"default": None, "help": "..."}."""
        if unknown := set(groups) - set(GROUPS):
            raise ValueError(f"no settings group {', '.join(sorted(unknown))}")
        for f in fields(cls):
            if f.metadata["group"] in groups:
                own = options.get(f.name, {})
                default = own.get("default", f.metadata.get("option_default", f.default))
                parser.add_argument(f"--{f.name.replace('_', '-')}", type=f.metadata["type"],
                                    choices=f.metadata["choices"], help=own.get("help", f.metadata["help"]),
                                    default=default() if callable(default) else default)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "Settings":
        """Settings from parsed options; a group the command did not include keeps its defaults."""
        given = {f.name: getattr(args, f.name) for f in fields(cls) if getattr(args, f.name, None) is not None}
        settings = cls(**given)
        if getattr(args, "run_dir", None) is None:
            settings.run_dir = Path("runs") / settings.ns
        return settings

    @classmethod
    def from_argv(cls, argv: list[str]) -> "Settings":
        parser = argparse.ArgumentParser()
        cls.add_arguments(parser)
        return cls.from_args(parser.parse_args(argv))

    def to_argv(self, groups: tuple[str, ...] = GROUPS) -> list[str]:
        """The options of these groups that are set (default: every one, what the supervisor and the
        services run with)."""
        argv = []
        for f in fields(self):
            value = getattr(self, f.name)
            if f.metadata["group"] in groups and value is not None:
                argv += [f"--{f.name.replace('_', '-')}", str(value)]
        return argv

    @property
    def served(self) -> tuple[str, ...]:
        """The dialog kinds of --skills, in services/skills' order."""
        chosen = self.skills.split(",")
        return tuple(kind for kind in SKILLS if kind in chosen)

    def edge_argv(self) -> list[str]:
        """The options of the commands at the edge (`opal chat`, `opal web`): deployment, world, building."""
        return self.to_argv(EDGE)
