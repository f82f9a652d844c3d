"""The persistent, versioned store of keyframes, observations, pose revisions and the scene graph."""
from graph_store.store import Store, open_store

__all__ = ["Store", "open_store"]
