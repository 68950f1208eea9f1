"""Clear errors when ``load()`` is given a file that is not a saved agent of the right class."""

from __future__ import annotations

import pickle
import zipfile
from typing import Any


class ClearLoadErrorsMixin:
    """
    Mixin for SB3 algorithms: ``load()`` of a truncated, corrupted or foreign ``.zip`` raises one ``ValueError``
    that says what is wrong and how to fix it, instead of a traceback from deep inside SB3, zipfile or torch.
    """

    @classmethod
    def load(cls, path: Any, *args: Any, **kwargs: Any) -> Any:
        env = kwargs.get("env", args[0] if args else None)
        if isinstance(env, str):
            # SB3's load() wraps env= as a Gymnasium env; an id string would otherwise surface as a corrupt file
            raise ValueError(
                f"{cls.__name__}.load(env=...) takes an environment instance, not its id: pass "
                f"env=gymnasium.make({env!r}) (or a VecEnv)"
            )
        try:
            return super().load(path, *args, **kwargs)  # type: ignore[misc]
        except FileNotFoundError:
            raise
        except (AssertionError, KeyError, ValueError, RuntimeError, EOFError, zipfile.BadZipFile,
                pickle.UnpicklingError, TypeError) as err:
            raise ValueError(
                f"Could not load a {cls.__name__} from {path!s}: the file is truncated or corrupted, or was not saved "
                f"by {cls.__name__}.save() ({type(err).__name__}: {err}). Load it with the class that saved it, or "
                "re-save the agent."
            ) from err
