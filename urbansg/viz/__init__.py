"""Pictures of the scene graph: a top-down PNG (``render``) and a self-contained HTML viewer (``viewer``)."""
