"""nlu on the bus: UserTurn -> Understanding (chapter 4's predicates and answers; chapter 6's
attributes and answers; chapter 3's beam of parses, with the agent's "<agent>.parser")."""
from __future__ import annotations

import dataclasses

from schemas.messages import HierarchyLabel, Understanding, UserTurn
from services.grounding.attribute_belief import description_attributes
from services.nlu.ccg.parser import SemanticParser
from services.nlu.command_parser import seed_parser, understand_command
from services.nlu.answers import cannot_tell, parse_example, parse_yes_no
from services.nlu.predicates import predicate_words
from services.runtime.service import Service
from services.trainer.model_store import AnnouncedModels, ModelStore
from services.worlds.context import office_world, policy_pool_cache, world_and_features


def understand(turn: UserTurn) -> Understanding:
    """A description when nothing is pending, else an answer to the pending query."""
    state = turn.state
    pending = state.pending
    if pending is None:
        words = predicate_words(turn.text)
        if not words:
            return Understanding(state=state, intent="unclear")
        predicates = list(words)
        return Understanding(state=dataclasses.replace(state, description=predicates, words={**state.words, **words}),
                             intent="describe", predicates=predicates)
    if pending.kind == "label":
        # "can't tell" answers the query (it is not asked again) and gives no label
        value = parse_yes_no(turn.text)
        answer = pending if cannot_tell(turn.text) else None if value is None else dataclasses.replace(pending,
                                                                                                       label=value)
    else:
        choice = parse_example(turn.text, state.train_objects)
        answer = (None if choice is None else
                  dataclasses.replace(pending, none_of_these=True) if choice == "none" else
                  dataclasses.replace(pending, example=choice))
    if answer is None:
        return Understanding(state=state, intent="unclear")
    answered = dataclasses.replace(state, asked=[*state.asked, answer], pending=None)
    return Understanding(state=answered, intent="answer", answer=answer)


def understand_attributes(turn: UserTurn, attributes: list[str], synonyms: dict[str, list[str]],
                          train_images: list[int]) -> Understanding:
    """Chapter 6: W_d of the description by string matching (section 6.4.2), or the answer to
    the pending clarification (confirmed / denied), label query or example query (labels).
    `train_images`: the ids of the dialog's active training images."""
    state = turn.state
    h = state.hierarchy
    pending = h.pending
    if pending is None:
        described = [attributes.index(a) for a in description_attributes(turn.text, synonyms)]
        return Understanding(state=dataclasses.replace(state, hierarchy=dataclasses.replace(
            h, described=described, description_text=turn.text)), intent="describe",
            predicates=[attributes[w] for w in described])
    answered = {"asked": [*h.asked, pending], "pending": None}
    if pending.kind == "example":
        choice = parse_example(turn.text, train_images)
        if choice is None:
            return Understanding(state=state, intent="unclear")
        found = [HierarchyLabel(choice, pending.attribute, True)] if choice != "none" else \
            [HierarchyLabel(image, pending.attribute, False) for image in train_images]
        answered["labels"] = [*h.labels, *found]
    elif not cannot_tell(turn.text):  # "can't tell" answers (not asked again) but confirms, denies, labels nothing
        value = parse_yes_no(turn.text)
        if value is None:
            return Understanding(state=state, intent="unclear")
        if pending.kind == "clarify":
            side = "confirmed" if value else "denied"
            answered[side] = [*getattr(h, side), pending.attribute]
        else:
            answered["labels"] = [*h.labels, HierarchyLabel(train_images[pending.image], pending.attribute, value)]
    return Understanding(state=dataclasses.replace(state, hierarchy=dataclasses.replace(h, **answered)),
                         intent="answer")


class NluService(Service):
    name = "nlu"

    def setup(self) -> None:
        self.office = office_world(self.settings)
        self.parsers = AnnouncedModels(self, ModelStore(self.settings.run_dir / "models"), ".parser",
                                       lambda path: SemanticParser.load(self.office, path), warm_start=True)
        self.seed = None  # the seed-initialised parser, for agents the trainer has not trained
        self.on_models(self.parsers.take)
        self.on("dialog/*/user", UserTurn, self._on_turn)

    def _on_turn(self, turn: UserTurn, key: str) -> None:
        if turn.state.commands is not None:
            parser, versions = self.parsers.get(turn.state.agent)
            if parser is None:
                self.seed = self.seed or seed_parser(self.office)[0]
                parser = self.seed
            self.emit(understand_command(turn, parser, versions))
            return
        h = turn.state.hierarchy
        if h is None:
            self.emit(understand(turn))
            return
        world, _ = world_and_features(self.settings)  # cached: loaded at the first chapter 6 dialog
        pools = policy_pool_cache(self.settings).pools(h.split_seed, h.split_fractions, h.sensitive)
        train_pool = pools[h.split]["classifier-train"]
        self.emit(understand_attributes(turn, world.attributes, world.synonyms,
                                        [int(i) for i in train_pool[h.train_positions]]))
