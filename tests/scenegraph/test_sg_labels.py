"""Label canonicalisation: synonyms collapse, case/space/plural robust, unknown words stay unknown."""
from __future__ import annotations

import pytest

from scenegraph.labels import CLASSES, DYNAMIC, STATIC, canonical_label, synonyms_of


@pytest.mark.parametrize("text, cls, layer", [
    ("traffic signal", "traffic light", STATIC), ("Signal Light", "traffic light", STATIC),
    ("traffic light", "traffic light", STATIC), ("  TRAFFIC   LIGHTS ", "traffic light", STATIC),
    ("traffic_signals", "traffic light", STATIC), ("sign", "traffic sign", STATIC),
    ("Road-Signs", "traffic sign", STATIC), ("a traffic sign", "traffic sign", STATIC),
    ("trees", "tree", STATIC), ("Tree", "tree", STATIC), ("lamp posts", "pole", STATIC),
    ("street light", "pole", STATIC), ("car", "car", DYNAMIC), ("Vehicles", "car", DYNAMIC),
    ("automobile", "car", DYNAMIC), ("van", "car", DYNAMIC), ("parked vehicle", "car", DYNAMIC),
    ("bicyclist", "cyclist", DYNAMIC), ("bike riders", "cyclist", DYNAMIC), ("the pedestrians", "pedestrian", DYNAMIC),
    ("people", "pedestrian", DYNAMIC), ("Person", "pedestrian", DYNAMIC),
])
def test_synonyms_map_to_one_class(text, cls, layer):
    assert canonical_label(text) == (cls, layer)


@pytest.mark.parametrize("text", ["", "   ", "building", "sky", "a photo of a tree", "traffic", "glass", "bus stop"])
def test_unknown_words_are_none(text):
    assert canonical_label(text) is None


def test_every_table_word_maps_to_its_class_in_any_case():
    for cls, (layer, _) in CLASSES.items():
        for word in synonyms_of(cls):
            assert canonical_label(word.upper()) == (cls, layer), word
            assert canonical_label(f" the {word} ") == (cls, layer), word


def test_every_simulator_synonym_is_canonicalised():
    """The simulator's detector draws labels from these synonyms; each kind must land on one class."""
    from urbansg.sources.sim.detector import VOCABULARY

    expected = {"car": "car", "parked_car": "car", "pedestrian": "pedestrian", "cyclist": "cyclist", "tree": "tree",
                "pole": "pole", "traffic_sign": "traffic sign", "traffic_light": "traffic light", "building": None}
    assert set(VOCABULARY) == set(expected), "simulator kinds changed: extend this table"
    for kind, words in VOCABULARY.items():
        for word in words:
            got = canonical_label(word)
            assert (got.cls if got else None) == expected[kind], (kind, word)


def test_the_agent_and_the_server_read_one_vocabulary():
    """Every word the agent makes an object or a track of is one the server keeps, with the same class and layer
    (before, two tables disagreed on 28 words: "bicycle" and "bike" were tracked by the agent and dropped by the
    server; now neither side makes a cyclist of a bicycle alone); words that only label points (buildings) make no
    object on either side."""
    from agent.vocabulary import SEMANTIC_CLASS, Role, kind_of, role_of
    from urbansg.core.vocabulary import CLASSES as ALL

    assert set(SEMANTIC_CLASS) == set(ALL)  # every class has its points' SemanticKITTI class
    for cls, (layer, words) in ALL.items():
        for word in (cls, *words):
            got = canonical_label(word)
            if layer == "other":
                assert got is None and role_of(word) is Role.OTHER, word
            else:
                assert got == (cls, layer) and kind_of(word) == cls and role_of(word).value == layer, word
    for word, (kind, role) in {"bicycle": (None, Role.OTHER), "bike": (None, Role.OTHER),
                               "house": ("building", Role.OTHER), "traffic lights": ("traffic light", Role.STATIC),
                               "bike riders": ("cyclist", Role.DYNAMIC)}.items():
        assert (kind_of(word), role_of(word)) == (kind, role), word
