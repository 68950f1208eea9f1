"""Clear errors when ``load()`` is given a file that is not a saved agent of the right class."""

from __future__ import annotations

import pathlib
import pickle
import zipfile
import zlib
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
        entries = _zip_entries(path)
        try:
            return super().load(path, *args, **kwargs)  # type: ignore[misc]
        except FileNotFoundError:
            raise
        except (AssertionError, KeyError, ValueError, RuntimeError, EOFError, zipfile.BadZipFile, zlib.error,
                pickle.UnpicklingError, TypeError) as err:
            raise ValueError(_explain(cls.__name__, path, err, entries)) from err


def _zip_entries(path: Any) -> list[str] | None:
    """The entries of the zip at ``path`` (SB3 adds ``.zip`` when missing), or None if it cannot be listed here."""
    if not isinstance(path, (str, pathlib.Path)):
        return None  # a file object: SB3 reads it
    candidates = [pathlib.Path(path), pathlib.Path(f"{path}.zip")]
    for candidate in candidates:
        if candidate.is_file():
            try:
                with zipfile.ZipFile(candidate) as archive:
                    names = archive.namelist()
            except (zipfile.BadZipFile, OSError, EOFError):
                return []
            # SB3 writes "data" first: a file that starts with it but whose directory lacks it lost its end (a
            # truncated zip whose last readable directory is that of a nested torch archive)
            if "data" not in names and _first_entry_name(candidate) == "data":
                return []
            return names
    return None


def _first_entry_name(path: pathlib.Path) -> str | None:
    """The name in the zip's first local file header (None if the file does not start with one)."""
    with open(path, "rb") as file:
        header = file.read(30)
        if len(header) < 30 or header[:4] != b"PK\x03\x04":
            return None
        name_length = int.from_bytes(header[26:28], "little")
        return file.read(name_length).decode("utf-8", errors="replace")


def _explain(name: str, path: Any, err: BaseException, entries: list[str] | None) -> str:
    """One line naming why the file does not load, and the fix."""
    head = f"Could not load a {name} from {path!s}"
    detail = f"{type(err).__name__}: {err}"
    message = str(err)
    if entries == [] or isinstance(err, (zipfile.BadZipFile, EOFError, zlib.error, pickle.UnpicklingError)) or (
        isinstance(err, RuntimeError) and any(w in message for w in ("PytorchStreamReader", "zip archive", "CRC"))
    ):
        return (f"{head}: the file is truncated or corrupted ({detail}). Re-save the agent, or copy the file again "
                "(a partial download or an interrupted save gives this).")
    if isinstance(err, ValueError) and "do not match" in message and "spaces" in message:
        return (f"{head}: the env passed to load() does not match the saved agent ({message}). Pass an env with the "
                "observation and action spaces the agent was trained on, or load without env= and set one with "
                "set_env() later.")
    if isinstance(err, AssertionError) and "must pass an environment" in message:
        # SB3's HerReplayBuffer (and MBPO's goal buffer, a subclass) is built with the env, also at load time
        return (f"{head}: its replay buffer (HER, for a goal env) needs the env at load time ({message}). Pass it: "
                f"{name}.load(path, env=env).")
    if entries is not None and "data" not in entries:
        return (f"{head}: the zip has no 'data' entry, so it is not a file saved by an SB3 algorithm's save() "
                f"(its entries: {', '.join(entries) or 'none'}).")
    if isinstance(err, KeyError) or "parameters do not match" in message or "Names of parameters" in message:
        saved = ", ".join(e for e in (entries or []) if e.endswith(".pth"))
        return (f"{head}: the file lacks parts a saved {name} has ({detail}; its parameter files: {saved or 'none'}). "
                f"It was saved by another class or an incompatible version, or entries were removed from it: load it "
                "with the class that saved it, or re-save the agent.")
    return (f"{head}: it was not saved by {name}.save() or by this version ({detail}). Load it with the class that "
            "saved it, or re-save the agent.")
