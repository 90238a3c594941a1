"""Model backends behind one small interface, chosen by name with lazy imports."""

from model_server.backends.base import BACKENDS, Backend, BackendRequest, BackendResult, ModelInfo, create_backend

__all__ = ["BACKENDS", "Backend", "BackendRequest", "BackendResult", "ModelInfo", "create_backend"]
