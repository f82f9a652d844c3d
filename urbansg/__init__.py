"""urbansg: collaborative open-vocabulary dynamic 3D scene graphs of urban driving scenes."""

__version__ = "0.1.0"
