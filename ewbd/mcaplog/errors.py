"""LogPathError lives in ewbd.errors; re-exported here for the package's users."""
from ewbd.errors import EwbdError, LogPathError

__all__ = ["EwbdError", "LogPathError"]
