"""``urbansg render`` (a PNG of the scene graph) and ``urbansg viewer`` (a self-contained HTML viewer)."""
from __future__ import annotations

from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("render")
    def render_cmd(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
                   out: str = typer.Option("map.png", help="PNG file to write"),
                   as_of: Optional[int] = typer.Option(None, "--as-of",
                                                       help="graph revision (default: current)")) -> None:
        """Draw the scene graph top-down (roads, objects, tracks, pose graphs, loop closures) into a PNG."""
        from urbansg.core.config import load_settings
        from urbansg.viz.render import render_map

        url = load_settings(db=db).db
        path = render_map(url, out, as_of)
        typer.echo(f"wrote {path}")

    @app.command("viewer")
    def viewer_cmd(db: Optional[str] = typer.Option(None, help="store URL (default: URBANSG_DB)"),
                   out: str = typer.Option("viewer.html", help="HTML file to write"),
                   title: str = typer.Option("urbansg scene graph", help="page title")) -> None:
        """Write one self-contained HTML file to explore the scene graph and its history offline."""
        from urbansg.core.config import load_settings
        from urbansg.viz.viewer import write_viewer

        url = load_settings(db=db).db
        path = write_viewer(url, out, title)
        typer.echo(f"wrote {path}")
