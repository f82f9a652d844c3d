"""The ground floor: errors, the one configuration, geometry, record types, semantic classes, the one label
vocabulary, query value types. It imports nothing of the project outside urbansg.core (tests/test_layers.py)."""
