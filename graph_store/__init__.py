"""The persistent, versioned store of keyframes, observations, pose revisions and the scene graph.

``Store`` and ``open_store`` load on first use, so that importing a light module of this package (``records``, the
record types the algorithms share) does not load SQLAlchemy, the drivers and pyarrow."""

__all__ = ["Store", "open_store"]


def __getattr__(name: str):
    if name in __all__:
        from graph_store import store

        return getattr(store, name)
    raise AttributeError(f"module 'graph_store' has no attribute {name!r}")
