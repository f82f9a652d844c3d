"""``urbansg slam`` (the worker) and ``urbansg export trajectories|semantic-map``; heavy imports stay inside commands."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def import_prior_map(store, prior, agent: str, source: str) -> tuple[int, int]:
    """One graph revision (cause 'import') with the prior map's nodes and edges; (revision, nodes created)."""
    from urbansg.core.scene import Layer

    store.register_agent(agent, f"prior map imported from {source}")
    ids = {}
    with store.graph_revision("import", f"{agent}:{source}") as g:
        for node in prior.nodes:
            ids[node.dsg_id] = g.create_node(Layer(node.layer), node.kind, position=node.position, label=node.label,
                                             box=node.box, attributes={**node.attributes, "prior_agent": agent},
                                             details={"source": source, "dsg_id": node.dsg_id})
        for source_id, target_id, kind in prior.edges:
            g.add_edge(ids[source_id], ids[target_id], kind)
    return store.current_graph_revision(), len(ids)


def _graph_as_of(db: str | None, as_of: int | None):
    """(revision, node versions, edge versions) of the store's graph as of ``as_of`` (default: current)."""
    from graph_store import open_store
    from urbansg.core.config import load_settings
    from urbansg.core.errors import ValidationError

    settings = load_settings(db=db)
    with open_store(settings.db, read_only=True) as store:
        current = store.current_graph_revision()
        if as_of is not None and not 0 < as_of <= current:
            raise ValidationError("--as-of", f"no graph revision {as_of} (the store has 1..{current})")
        return as_of or current, store.nodes_as_of(as_of), store.edges_as_of(as_of)


def register(app: typer.Typer) -> None:
    export_app = typer.Typer(no_args_is_help=True, help="export results from the store")
    app.add_typer(export_app, name="export")
    import_app = typer.Typer(no_args_is_help=True, help="import into the store")
    app.add_typer(import_app, name="import")

    @import_app.command("dsg")
    def import_dsg_cmd(file: str = typer.Argument(..., help="a Spark-DSG file (.json, as DynamicSceneGraph.save writes)"),
                       agent: str = typer.Option(..., help="the agent whose prior map it is (registered if new)"),
                       db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)")) -> None:
        """Load a Spark-DSG scene graph as a prior map: its objects and places become nodes of one revision (cause
        'import'); the builder leaves them alone."""
        from graph_store import open_store
        from scenegraph.dsg_import import read_dsg
        from urbansg.core.config import load_settings
        from urbansg.core.errors import ValidationError

        if not Path(file).is_file():
            raise ValidationError("FILE", f"no such file: {file}")
        try:
            prior = read_dsg(file)
        except (RuntimeError, ValueError, KeyError) as exc:  # spark_dsg's loader on a file that is not a DSG
            raise ValidationError("FILE", f"{file} is not a Spark-DSG file ({str(exc).splitlines()[0]})") from None
        settings = load_settings(db=db)
        with open_store(settings.db) as store:
            revision, created = import_prior_map(store, prior, agent, Path(file).name)
        skipped = f"; left out {prior.skipped}" if prior.skipped else ""
        typer.echo(f"{file}: revision {revision}, {created} nodes and {len(prior.edges)} edges imported for {agent}"
                   + skipped)

    @app.command("slam")
    def slam_cmd(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
                 wait: bool = typer.Option(False, "--wait",
                                           help="if another SLAM worker runs on the store, wait for it to stop"),
                 ) -> None:
        """Run the collaborative SLAM worker until SIGTERM/SIGINT (restart-safe: it resumes from the store).
        One per store: a second one is refused, or waits with --wait."""
        import signal
        import threading

        from slam.worker import run_worker
        from urbansg.core.config import load_settings
        from urbansg.core.logs import configure_logging
        from urbansg.lifeline import exit_with_parent

        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        exit_with_parent()  # when `urbansg serve` started this process
        settings = load_settings(db=db)
        configure_logging(settings.log.level, settings.log.format)
        run_worker(settings, stop, settings.slam, wait)

    @export_app.command("trajectories")
    def export_trajectories_cmd(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
                                out: str = typer.Option(..., help="output folder"),
                                fmt: str = typer.Option("tum", "--format", help="tum | kitti (+ AGENT.times.txt)")) -> None:
        """Write each agent's optimised trajectory (TUM or KITTI) and the pose graph (g2o, integer keys)."""
        from graph_store import open_store
        from slam.export import export_trajectories
        from urbansg.core.config import load_settings, write_settings
        from urbansg.core.errors import ValidationError
        from urbansg.sources.tum import TRAJECTORY_FORMATS

        if fmt not in TRAJECTORY_FORMATS:
            raise ValidationError("--format", f"one of {', '.join(TRAJECTORY_FORMATS)}, got {fmt!r}")
        settings = load_settings(db=db)
        with open_store(settings.db, read_only=True) as store:
            paths = export_trajectories(store, out, settings.slam, fmt)
        paths["config"] = write_settings(settings, Path(out) / "config.json")
        for name, path in paths.items():
            typer.echo(f"{name}: {path}")

    @export_app.command("dsg")
    def export_dsg_cmd(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
                       out: str = typer.Option(..., help="output file (.json; Spark-DSG's own JSON format)"),
                       as_of: Optional[int] = typer.Option(None, help="graph revision (default: current)")) -> None:
        """Write the scene graph as a Spark-DSG DynamicSceneGraph (spark_dsg.DynamicSceneGraph.load reads it)."""
        from scenegraph.dsg_export import build_dsg

        revision, nodes, edges = _graph_as_of(db, as_of)
        graph, result = build_dsg(nodes, edges, revision)
        graph.save(out, include_mesh=False)
        typer.echo(f"{out}: revision {result.revision}, nodes {result.nodes}, {result.edges} edges"
                   + (f" ({result.shared_pairs} edges shared a pair with another and were merged)"
                      if result.shared_pairs else ""))

    @export_app.command("graph")
    def export_graph_cmd(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
                         out: str = typer.Option(..., help="output file"),
                         fmt: str = typer.Option("node-link", "--format", help="node-link (JSON) | graphml"),
                         as_of: Optional[int] = typer.Option(None, help="graph revision (default: current)")) -> None:
        """Write the scene graph for networkx (node-link JSON or GraphML; networkx reads both back)."""
        from scenegraph.nx_export import build_networkx, write_networkx
        from urbansg.core.errors import ValidationError

        if fmt not in ("node-link", "graphml"):
            raise ValidationError("--format", f"node-link or graphml, got {fmt!r}")
        revision, nodes, edges = _graph_as_of(db, as_of)
        graph = build_networkx(nodes, edges, revision)
        write_networkx(graph, out, fmt)
        typer.echo(f"{out}: revision {revision}, {graph.number_of_nodes()} nodes, {graph.number_of_edges()} edges")

    @export_app.command("semantic-map")
    def export_semantic_map_cmd(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
                                out: str = typer.Option(..., help="output file: .ply, .pcd (Open3D) or .las (laspy)"),
                                as_of: Optional[int] = typer.Option(None, help="graph revision (default: current)"),
                                voxel: float = typer.Option(0.2, help="keep one point per voxel and class (metres; 0: all)")) -> None:
        """Write the map layer's semantic point cloud (world frame, coloured by class, class id per point)."""
        from graph_store import open_store
        from scenegraph.map_export import export_semantic_map
        from urbansg.core.config import load_settings, write_settings

        settings = load_settings(db=db)
        with open_store(settings.db, read_only=True) as store:
            result = export_semantic_map(store, out, as_of, voxel or None)
        write_settings(settings, Path(out).with_suffix(".config.json"))
        typer.echo(f"{result.path}: {result.points} points from {result.keyframes} keyframes; points per class "
                   f"{result.classes}")
