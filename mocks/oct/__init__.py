"""Mock swept-source OCT: synthetic volumes (render) served over the framed stream (server)."""

from mocks.oct.render import Renderer, Surface, render
from mocks.oct.server import OCTMock

__all__ = ["OCTMock", "Renderer", "Surface", "render"]
