"""Every message on the bus, as a versioned dataclass.

Dialog messages carry the compact `DialogState` (DESIGN.md, principle 1) so no
service keeps per-dialog memory: any instance can take any turn.
Each message class names its `KIND` (the MCAP channel) and its `VERSION`;
`key(ns)` gives the Zenoh key it is published on.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Optional


@dataclass
class Query:
    """An active-learning question the system asked (or may ask), and its answer."""

    kind: str  # "label" | "example"
    predicate: str
    on_topic: bool
    object_id: Optional[int] = None  # label queries ask about one object
    label: Optional[bool] = None  # answer to a label query
    example: Optional[int] = None  # answer to an example query: an object id
    none_of_these: bool = False  # answer to an example query: no object fits


@dataclass
class HierarchyQuery:
    """A question of chapter 6's hierarchical policy."""

    kind: str  # "clarify" (about the target) | "label" (about an active training image) | "example"
    attribute: int
    image: int = -1  # label queries: the image's place among state.hierarchy.train_positions


@dataclass
class HierarchyLabel:
    image: int  # an image id
    attribute: int
    value: bool


@dataclass
class HierarchyState:
    """A chapter 6 dialog: which policy split, the active sets grounding retrieved, and what
    the user said; the levels are the agent's model's, the phase is DialogState.phase (in
    "initialisation" the static policies act, with the oracle's clarifications). Turn t of
    the state is the policy's t-th decision."""

    dialog_seed: str  # every service draws from (dialog_seed, turn, purpose)
    split: str  # the policy split whose pools the dialog uses: "train" | "test"
    split_seed: int  # section 6.5.1's split of the attributes ...
    split_fractions: list[float]  # ... with these fractions (test, val, train) ...
    sensitive: list[int] = field(default_factory=list)  # ... and without these attributes' images
    max_turns: int = 20
    active_images: int = 1000
    one_attribute: bool = False
    description_text: str = ""
    described: list[int] = field(default_factory=list)  # W_d, attribute indices
    test_images: list[int] = field(default_factory=list)  # the active test set, by retrieval (image ids)
    train_positions: list[int] = field(default_factory=list)  # the active training set: places in the training pool
    confirmed: list[int] = field(default_factory=list)
    denied: list[int] = field(default_factory=list)
    asked: list[HierarchyQuery] = field(default_factory=list)
    pending: Optional[HierarchyQuery] = None
    labels: list[HierarchyLabel] = field(default_factory=list)  # from label and example answers
    oracle_target: int = -1  # imitating: the target's id and true labels, for the oracle's clarification
    oracle_truth: list[int] = field(default_factory=list)


@dataclass
class CommandAct:
    """Chapter 3's system acts: ask to repeat the command, confirm a goal (action + args) or an
    argument (role = value), request an argument (role), execute a goal (ends the dialog)."""

    kind: str  # "repeat" | "confirm" | "request" | "execute"
    action: str = ""
    args: dict[str, str] = field(default_factory=dict)
    role: str = ""
    value: str = ""


@dataclass
class CommandPartition:
    goals: list[int]  # indices into the building's goals (OfficeWorld.goals())
    belief: float


@dataclass
class CommandTurn:
    act: CommandAct  # the system act the response answered
    text: str


@dataclass
class CommandStep:
    """A system turn, for the policy's learning: Table 3.1's features and the summary act."""

    features: list[float]
    act: int  # index into SUMMARY_ACTS


@dataclass
class CommandState:
    """Chapter 3 dialogs: the HIS belief, the last system act, and the dialog so far."""

    dialog_seed: str  # every service draws from (dialog_seed, turn, purpose)
    policy: str = "learned"  # "static" | "learned" (KTD-Q "<agent>.command-policy")
    explore: bool = False  # epsilon-greedy (training dialogs of a learning agent)
    beam_size: int = 10
    max_turns: int = 20
    speaker: str = ""  # the person talking (a person id of the building) whom "me", "my" and "I" name; "" unknown
    act: CommandAct = field(default_factory=lambda: CommandAct("repeat"))  # the opening "What should I do?"
    belief: list[CommandPartition] = field(default_factory=list)  # empty: every goal in one partition
    previous_top: list[int] = field(default_factory=list)
    turns: list[CommandTurn] = field(default_factory=list)
    steps: list[CommandStep] = field(default_factory=list)


@dataclass
class DialogState:
    session: str
    agent: str
    round: int
    training: bool  # training round (inquisitive agents ask extra questions)
    test_objects: list[int]  # the objects the target is among
    train_objects: list[int]  # the objects the system may ask about
    turn: int = 0
    seed: int = 0  # the dialog's random seed: every service draws from (seed, turn), so replays repeat
    description: list[str] = field(default_factory=list)  # predicates of the user's description
    words: dict[str, str] = field(default_factory=dict)  # predicate (stem) -> the word the user typed, for questions
    asked: list[Query] = field(default_factory=list)  # answered queries, in order
    pending: Optional[Query] = None  # the query awaiting the user's answer
    # chapter 5: "" = the chapter 4 agent named by `agent`; "static" = the static policy of
    # section 5.4.4; else the name of the learned policy model that acts (e.g. "<agent>.policy")
    policy: str = ""
    phase: str = ""  # chapter 5: "initialisation" (the static policy acts, the learned one learns), "training", "testing"
    hierarchy: Optional[HierarchyState] = None  # chapter 6 dialogs
    commands: Optional[CommandState] = None  # chapter 3 dialogs
    # chapter 4, thesis protocol: label queries only about (predicate, object) pairs the agent has no label for yet
    unlabeled_only: bool = False
    # the dialog's skill (services/skills): "objects" (chapters 4-5), "commands" (3), "hierarchy" (6-7)
    kind: str = "objects"

    def __post_init__(self):
        # logs recorded before `kind` existed said it by the sub-state alone
        if self.kind == "objects":
            self.kind = "commands" if self.commands is not None else "hierarchy" if self.hierarchy is not None \
                else "objects"

    def problem(self) -> str | None:
        """A kind without its sub-state, or a sub-state of another kind, is no dialog."""
        has = {"objects": self.commands is None and self.hierarchy is None,
               "commands": self.commands is not None and self.hierarchy is None,
               "hierarchy": self.hierarchy is not None and self.commands is None}
        if self.kind not in has:
            return f"unknown dialog kind {self.kind[:40]!r} (kinds: {', '.join(has)})"
        return None if has[self.kind] else f"a {self.kind} dialog's state has the wrong sub-state"


@dataclass
class UserTurn:
    KIND = "UserTurn"
    VERSION = 1
    state: DialogState
    text: str

    def key(self, ns: str) -> str:
        return dialog_key(ns, self.state.session, "user")


@dataclass
class CommandParse:
    logical_form: str
    score: float  # normalised over the beam
    category: str


@dataclass
class Understanding:
    """What nlu made of a user turn: description predicates, or an answer to `state.pending`."""

    KIND = "Understanding"
    VERSION = 1
    state: DialogState
    intent: str  # "describe" | "answer" | "unclear"
    predicates: list[str] = field(default_factory=list)
    answer: Optional[Query] = None  # the answered query (also appended to state.asked)
    parses: list[CommandParse] = field(default_factory=list)  # chapter 3: the beam, best first
    model_versions: dict[str, int] = field(default_factory=dict)

    def key(self, ns: str) -> str:
        return dialog_key(ns, self.state.session, "nlu")


@dataclass
class PredicateInfo:
    """What grounding knows of one predicate, for selection."""

    predicate: str
    positives: int
    negatives: int
    kappa: float  # C(p): Cohen's kappa by cross-validation, 0 without a classifier
    has_classifier: bool
    train_confidence: list[float]  # kappa(p, o) for each of state.train_objects
    train_margin: list[float] = field(default_factory=list)  # m(p, o), the classifier's signed margin, per train object
    train_unlabeled: list[float] = field(default_factory=list)  # fraction of each train object's neighbours unlabeled for p
    train_labeled: list[bool] = field(default_factory=list)  # whether the agent has a label for p on each train object
    dialog_fraction: float = 0.0  # fraction of the agent's earlier dialogs whose description had p
    dialog_success: float = 0.0  # success rate of those dialogs
    new: bool = False  # never heard in an earlier dialog and no labels


@dataclass
class Grounding:
    KIND = "Grounding"
    VERSION = 1
    state: DialogState
    intent: str
    scores: list[float]  # sum_p d(p, o) * C(p) for each of state.test_objects
    guess: int  # the best test object
    predicates: list[PredicateInfo]  # every predicate the agent has heard
    model_versions: dict[str, int] = field(default_factory=dict)
    votes: list[float] = field(default_factory=list)  # sum_p d(p, o), unweighted, for each test object
    top_two_agree: bool = False  # the two most confident description classifiers pick the same test object
    train_density: list[float] = field(default_factory=list)  # mean cosine distance of each train object to the world
    # d(p, o) in {-1, 1} of p_best and p_sec, the description's two most confident classifiers (Table 5.2),
    # for each test object; empty when the description has no such classifier
    best_decisions: list[float] = field(default_factory=list)
    second_decisions: list[float] = field(default_factory=list)

    def key(self, ns: str) -> str:
        return dialog_key(ns, self.state.session, "grounding")


@dataclass
class AttributeGrounding:
    """Chapter 6: the belief over the active test images (Eq. 6.1-6.2) and the guess (Eq. 6.3)."""

    KIND = "AttributeGrounding"
    VERSION = 1
    state: DialogState
    log_belief: list[float]  # for each of state.hierarchy.test_images
    guess: int  # an image id
    model_versions: dict[str, int] = field(default_factory=dict)

    def key(self, ns: str) -> str:
        return dialog_key(ns, self.state.session, "attributes")


@dataclass
class HierarchyCandidates:
    """Chapter 6: what selection offers the hierarchical policy at one turn (TurnCandidates)."""

    KIND = "HierarchyCandidates"
    VERSION = 1
    state: DialogState
    guess: int
    summary: list[float]  # the belief's entropy, top two, their difference, max - mean
    gains: list[float]  # J(w), every attribute
    f1: list[float]
    description_f1: float
    static_clarification: Optional[int] = None
    static_active: Optional[HierarchyQuery] = None
    static_active_margin: Optional[float] = None
    clarifications: list[int] = field(default_factory=list)  # learned pi_C's candidates ...
    clarification_rows: list[list[float]] = field(default_factory=list)  # ... and their rows
    actions: list[HierarchyQuery] = field(default_factory=list)  # learned pi_AL's reduced space ...
    action_rows: list[list[float]] = field(default_factory=list)  # ... its rows ...
    action_margins: list[Optional[float]] = field(default_factory=list)  # ... and label queries' margins
    model_versions: dict[str, int] = field(default_factory=dict)

    def key(self, ns: str) -> str:
        return dialog_key(ns, self.state.session, "hierarchy")


@dataclass
class CommandHypothesis:
    kind: str  # "command" | "entity" | "confirmation" | "none"
    goals: list[int]  # the goals it is consistent with
    probability: float


@dataclass
class CommandGrounding:
    """Chapter 3: grounding's HIS update (the new belief is in state.commands.belief)."""

    KIND = "CommandGrounding"
    VERSION = 1
    state: DialogState
    hypotheses: list[CommandHypothesis]
    model_versions: dict[str, int] = field(default_factory=dict)

    def key(self, ns: str) -> str:
        return dialog_key(ns, self.state.session, "command-grounding")


@dataclass
class CommandCandidates:
    """Chapter 3: the summary state (Table 3.1) and the full act of each summary act."""

    KIND = "CommandCandidates"
    VERSION = 1
    state: DialogState
    features: list[float]
    acts: list[CommandAct]  # in SUMMARY_ACTS order
    static: int  # the hand-written policy's choice
    model_versions: dict[str, int] = field(default_factory=dict)

    def key(self, ns: str) -> str:
        return dialog_key(ns, self.state.session, "command-candidates")


@dataclass
class CandidateQuery:
    kind: str  # "label" | "example"
    predicate: str
    on_topic: bool
    object_id: Optional[int] = None
    probability: float = 0.0  # the selection distribution (Eq. 4.1 for label queries)
    features: list[float] = field(default_factory=list)


@dataclass
class Candidates:
    KIND = "Candidates"
    VERSION = 1
    state: DialogState
    guess: int
    scores: list[float]
    queries: list[CandidateQuery]
    model_versions: dict[str, int] = field(default_factory=dict)
    guess_features: list[float] = field(default_factory=list)  # how likely the guess is right (section 5.4.6)

    def key(self, ns: str) -> str:
        return dialog_key(ns, self.state.session, "candidates")


@dataclass
class SystemAct:
    KIND = "SystemAct"
    VERSION = 1
    state: DialogState
    act: str  # "label_query" | "example_query" | "guess"; chapter 6 also "clarification"
    text: str
    query: Optional[Query] = None
    guess: Optional[int] = None
    model_versions: dict[str, int] = field(default_factory=dict)
    choices: dict[str, int] = field(default_factory=dict)  # chapter 6: the row each learned level chose ...
    decision_rows: list[list[float]] = field(default_factory=list)  # ... and pi_D's rows
    command: Optional[CommandAct] = None  # chapter 3: the full act

    def key(self, ns: str) -> str:
        return dialog_key(ns, self.state.session, "system")


@dataclass
class Action:
    """Actions out: a command dialog's executed goal, for an executor (a robot's action server, a
    simulator) to perform; it answers with an ActionResult."""

    KIND = "Action"
    VERSION = 1
    session: str  # the dialog
    action: str  # the goal's action: "navigate" | "bring"
    args: dict[str, str]  # its arguments, knowledge-base ids: {"location": ..} | {"item": .., "recipient": ..}
    speaker: str = ""  # who asked, a person id ("" unknown)

    def key(self, ns: str) -> str:
        return f"opal/{ns}/actions/{self.session}"


@dataclass
class ActionResult:
    KIND = "ActionResult"
    VERSION = 1
    session: str
    success: bool
    reason: str = ""  # why it failed, in words a person reads ("the kitchen door is locked")
    executor: str = ""  # which executor answered ("" none did: the edge's timeout)

    def key(self, ns: str) -> str:
        return f"opal/{ns}/actions/{self.session}/result"


@dataclass
class Outcome:
    KIND = "Outcome"
    VERSION = 1
    state: DialogState
    target: int
    guess: int
    success: bool
    gave_up: bool = False  # chapter 3: the user gave up (no action was executed)
    action_result: Optional[ActionResult] = None  # chapter 3: what the executor did with the executed goal

    def key(self, ns: str) -> str:
        return dialog_key(ns, self.state.session, "outcome")


@dataclass
class Label:
    KIND = "Label"
    VERSION = 1
    label_id: str  # unique: session/answer/predicate/object, so a label seen twice deduplicates
    agent: str
    predicate: str
    object_id: int
    value: bool
    session: str
    turn: int  # the answer's position in the dialog (1 = first answer)

    def key(self, ns: str) -> str:
        return f"opal/{ns}/labels"


@dataclass
class ModelVersion:
    KIND = "ModelVersion"
    VERSION = 1
    name: str  # scoped by agent: "<agent>.classifiers", or a learned dialog policy "<agent>.policy"
    version: int
    content_hash: str
    path: str  # on the trainer's host; elsewhere fetch opal/<ns>/artifacts/<name>/<version>
    metrics: dict[str, float] = field(default_factory=dict)
    barrier: Optional[str] = None  # the TrainBarrier batch this version answers

    def key(self, ns: str) -> str:
        return f"opal/{ns}/models/{self.name}"

    def problem(self) -> str | None:
        """Why a received announcement is refused: its name becomes a folder of the model store."""
        if not valid_model_name(self.name):
            return f"model name {self.name[:80]!r} is not a name (letters, digits, '.', '_', '-'; no '..')"
        if not 1 <= self.version <= MAX_MODEL_VERSION:
            return f"model version {self.version} is outside 1..{MAX_MODEL_VERSION}"
        return None


MODEL_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
MAX_MODEL_VERSION = 2**31  # far beyond any run's, and safe in every receiver's int64 arithmetic


def valid_model_name(name: str) -> bool:
    """A model name is one folder name of the store: no separators, no '..' (path traversal)."""
    return MODEL_NAME.fullmatch(name) is not None and ".." not in name


@dataclass
class TrainBarrier:
    """Experiments (barrier schedule): the batch of dialogs `sessions` is over; retrain the
    agent's models on everything so far and announce the version with `barrier` = batch;
    with `policy`, also update that learned dialog policy from the batch's episodes. Without
    `refit`, the announced version has the batch's labels and heard predicates but keeps the
    classifiers as they were (chapter 4's thesis protocol refits them between rounds, l.663)."""

    KIND = "TrainBarrier"
    VERSION = 1
    agent: str
    batch: str
    sessions: list[str]
    policy: str = ""
    refit: bool = True

    def key(self, ns: str) -> str:
        return f"opal/{ns}/trainer/barrier"


@dataclass
class HierarchyReset:
    """Chapter 6 experiments: start a condition's phase for `agent`. The trainer pretrains the
    attribute-net once per world and split (section 6.5.2), resets the classifier, what it was
    taught and the description history to the pretrained state, creates fresh learned levels
    (`levels`, at "initialisation") or keeps them frozen ("testing"), and announces the model
    "<agent>.hierarchy" with barrier = `request`."""

    KIND = "HierarchyReset"
    VERSION = 1
    agent: str
    request: str
    phase: str  # "initialisation" | "testing"
    levels: list[str]
    seed: int  # the experiment's: the learned levels' initial weights
    split_seed: int  # section 6.5.1's split
    split_fractions: list[float]  # test, val, train attributes
    sensitive: list[int] = field(default_factory=list)
    pretrain_epochs: int = 30
    rewards: list[float] = field(default_factory=lambda: [20.0, -20.0, -1.0])  # correct, wrong, per question

    def key(self, ns: str) -> str:
        return f"opal/{ns}/trainer/hierarchy-reset"


@dataclass
class CommandReset:
    """Chapter 3 experiments: start `agent` afresh. The trainer forgets the agent's command
    dialogs, trains the seed parser on template pairs for `goals` (the training goals), creates
    a fresh KTD-Q policy (or a copy of agent `policy_from`'s), and announces "<agent>.parser"
    and "<agent>.command-policy" with barrier = `request`."""

    KIND = "CommandReset"
    VERSION = 1
    agent: str
    request: str
    goals: list[int]
    policy_from: str = ""

    def key(self, ns: str) -> str:
        return f"opal/{ns}/trainer/command-reset"


@dataclass
class CommandBarrier:
    """Chapter 3: a batch of command dialogs is over. With `parser`, the trainer retrains the
    parser from the seed pairs and the pairs induced from every successful dialog of the agent
    since its reset; `policy` = "learn" runs KTD-Q over the episodes of `sessions`, "imitate"
    fits the policy to the static one's (section 3.5). Both models are then announced with
    barrier = `batch`."""

    KIND = "CommandBarrier"
    VERSION = 1
    agent: str
    batch: str
    sessions: list[str]
    parser: bool = False
    policy: str = ""  # "" | "learn" | "imitate"

    def key(self, ns: str) -> str:
        return f"opal/{ns}/trainer/command-barrier"


@dataclass
class SurveyResponse:
    """A person's exit survey after a web dialog (chapter 7): Likert answers 0-4 by question."""

    KIND = "SurveyResponse"
    VERSION = 1
    session: str
    agent: str
    answers: dict[str, int]
    comment: str
    completion_code: str
    success: bool  # whether the person said the system got it right

    def key(self, ns: str) -> str:
        return f"opal/{ns}/gateway/survey/{self.session}"


@dataclass
class Committed:
    """The trainer stored every label of a finished dialog (acknowledges its Outcome): the edge
    re-sends an Outcome until it sees this, so no answer is lost while a trainer restarts."""

    KIND = "Committed"
    VERSION = 1
    session: str
    labels: int  # labels the dialog's answers give (already-stored ones included)

    def key(self, ns: str) -> str:
        return f"opal/{ns}/trainer/committed/{self.session}"


@dataclass
class Handoff:
    """Live swap, make-before-break: each message of `service` is handled by exactly one
    instance, chosen by its publish time: before `at_ns` by `old_instance`, from `at_ns` on by
    `new_instance` (every instance sees every publication; the publish time decides)."""

    KIND = "Handoff"
    VERSION = 1
    service: str
    old_instance: str
    new_instance: str
    at_ns: int

    def key(self, ns: str) -> str:
        return f"opal/{ns}/control/{self.service}"


@dataclass
class StudyAnswer:
    """One answer a person gave on a web page, with what the page showed: the property word it
    asked about and the ids of its images (`opal study export` writes these)."""

    KIND = "StudyAnswer"
    VERSION = 1
    session: str
    agent: str
    turn: int  # the dialog's turn the answer was sent in
    act: str  # "description" | "clarification" | "label_query" | "example_query" | "guess"
    question: str  # the page's question, as the person read it
    property: str  # the property word asked about ("" for the description and the guess)
    images: list[int]  # the images the page showed, the target first when it was shown
    answer: str  # "yes" | "no" | "can't tell" | "none of these" | an image id | the text typed

    def key(self, ns: str) -> str:
        return f"opal/{ns}/gateway/answer/{self.session}"


@dataclass
class SessionAbandoned:
    """A web session the person left idle for the gateway's session timeout: it ends here
    (its memory is freed), unfinished or, with `finished`, with only the survey left."""

    KIND = "SessionAbandoned"
    VERSION = 1
    session: str
    agent: str
    turns: int
    idle_s: float
    finished: bool

    def key(self, ns: str) -> str:
        return f"opal/{ns}/gateway/abandoned/{self.session}"


@dataclass
class BusError:
    KIND = "BusError"
    VERSION = 1
    service: str
    instance: str
    source_key: str  # where the offending message arrived
    error: str
    count: int  # errors this instance has reported so far

    def key(self, ns: str) -> str:
        return f"opal/{ns}/errors"


@dataclass
class GroundRequest:
    """`opal ground` (grounding as an API): rank objects for a description with an agent's current
    models. A query to the grounding service, answered by a GroundReply."""

    KIND = "GroundRequest"
    VERSION = 1
    description: str
    agent: str
    objects: list[int] = field(default_factory=list)  # the objects to rank; empty: every object of the world

    def key(self, ns: str) -> str:
        return f"opal/{ns}/ground"


@dataclass
class PredicateScore:
    predicate: str  # the stem
    word: str  # as the description wrote it
    backend: str  # "classifier", "embedding", "embedding, zero-shot" (a word never labelled) or "none"
    kappa: float  # its confidence C(p); 0: it does not count


@dataclass
class RankedObject:
    object_id: int
    name: str  # what the world calls it: a photo's file, an emoji's name, a tabletop object's attributes
    score: float  # section 5.4.1: sum over the predicates of d(p, o) * C(p)
    margins: list[float]  # m(p, o) in [-1, 1], per predicate of the reply


@dataclass
class GroundReply:
    KIND = "GroundReply"
    VERSION = 1
    agent: str
    description: str
    predicates: list[PredicateScore]
    ranking: list[RankedObject]  # best first
    model_versions: dict[str, int]
    error: str = ""  # why nothing was ranked (a bad request, an object outside the world)

    def key(self, ns: str) -> str:
        return f"opal/{ns}/ground"


MESSAGES = (UserTurn, Understanding, Grounding, Candidates, SystemAct, Outcome, Label, ModelVersion, TrainBarrier,
            Committed, Handoff, BusError, AttributeGrounding, HierarchyCandidates, HierarchyReset,
            CommandGrounding, CommandCandidates, CommandReset, CommandBarrier, SurveyResponse, StudyAnswer,
            SessionAbandoned, GroundRequest, GroundReply, Action, ActionResult)
QUERIES = (GroundRequest, GroundReply)  # a query's request and reply: served and asked for, not published
MESSAGE_TYPES = {cls.KIND: cls for cls in MESSAGES}
NESTED = (DialogState, Query, PredicateInfo, CandidateQuery, HierarchyQuery, HierarchyLabel, HierarchyState,
          CommandAct, CommandPartition, CommandTurn, CommandStep, CommandState, CommandParse, CommandHypothesis,
          PredicateScore, RankedObject)

DIALOG_STAGES = {"user": UserTurn, "nlu": Understanding, "grounding": Grounding,
                 "candidates": Candidates, "system": SystemAct, "outcome": Outcome,
                 "attributes": AttributeGrounding, "hierarchy": HierarchyCandidates,
                 "command-grounding": CommandGrounding, "command-candidates": CommandCandidates}


def dialog_key(ns: str, session: str, stage: str) -> str:
    return f"opal/{ns}/dialog/{session}/{stage}"


def artifact_key(ns: str, name: str, version: int) -> str:
    return f"opal/{ns}/artifacts/{name}/{version}"
