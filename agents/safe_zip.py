"""Read an SB3 model ``.zip`` as data only: the JSON ``data`` record and the weights, never unpickling code.

An SB3 zip holds ``data`` (JSON; objects JSON cannot hold, such as the
policy class, the spaces and the schedules, are base64 pickles under
``":serialized:"``), ``policy.pth`` (the policy's ``state_dict``) and other
``.pth`` files.  SB3's own ``load`` unpickles every ``":serialized:"`` entry,
so a file from someone else can run code.  Here:

- ``data`` is parsed with :func:`json.loads`; its pickles are never
  unpickled, but each is disassembled (:mod:`pickletools`, which reads opcodes
  and runs nothing) and the zip is refused when one refers to anything but
  numpy arrays, Gymnasium spaces, a deque and SB3's own classes
  (:data:`ALLOWED_GLOBALS`): a pickle that names ``builtins.exec``,
  ``os.system`` or any other callable is a payload, not a model;
- every ``.pth`` is loaded with ``torch.load(weights_only=True)``, torch's
  restricted unpickler, which refuses anything but tensors and plain containers
  without running it.

Whatever does not pass raises :class:`NeedsPickle` (a ``ValueError``) naming
the file and the entry; the caller decides whether ``--trust-pickle`` lets
SB3 load the file instead.

>>> import pickle
>>> globals_of(pickle.dumps({"a": [1, 2.0]}))
[]
>>> globals_of(pickle.dumps(exec))
[('builtins', 'exec')]
"""

from __future__ import annotations

import base64
import io
import json
import pickletools
import zipfile
from pathlib import Path

# (module, name) pairs a data pickle of SB3 2.x may refer to; a module ending in "." admits its sub-modules' classes.
ALLOWED_GLOBALS = {
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    ("numpy._core.numeric", "_frombuffer"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy.random._pickle", "__generator_ctor"),
    ("numpy.random._pickle", "__bit_generator_ctor"),
    ("numpy.random._pickle", "__randomstate_ctor"),
    ("numpy.random._pcg64", "PCG64"),
    ("numpy.random._mt19937", "MT19937"),
    ("numpy.random._philox", "Philox"),
    ("numpy.random._sfc64", "SFC64"),
    ("numpy.random.bit_generator", "SeedSequence"),
    ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
    ("collections", "deque"),
    ("collections", "OrderedDict"),
    ("stable_baselines3.common.utils", "FloatSchedule"),
    ("stable_baselines3.common.utils", "ConstantSchedule"),
    ("stable_baselines3.common.utils", "LinearSchedule"),
    ("stable_baselines3.common.type_aliases", "TrainFreq"),
    ("stable_baselines3.common.type_aliases", "TrainFrequencyUnit"),
    ("agents.axle_shared", "AxleSharedPolicy"),  # the project's own policy class (agents/axle_shared.py)
}
ALLOWED_MODULES = {  # classes (public names) of these modules
    "gymnasium.spaces.box",
    "gymnasium.spaces.discrete",
    "gymnasium.spaces.multi_discrete",
    "gymnasium.spaces.multi_binary",
    "stable_baselines3.common.policies",
    "stable_baselines3.sac.policies",
    "stable_baselines3.ppo.policies",
    "stable_baselines3.common.buffers",
}
_STRING_OPS = {"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING", "BINSTRING", "STRING"}
_MEMO_GET = {"GET", "BINGET", "LONG_BINGET"}
_MEMO_PUT = {"PUT", "BINPUT", "LONG_BINPUT"}
_NO_PUSH = {"MEMOIZE", "FRAME", "PROTO", "STOP", "MARK"} | _MEMO_PUT
_UNRESOLVED = ("?", "?")


class NeedsPickle(ValueError):
    """The file can be read only by unpickling (running) what it stores."""


def globals_of(blob: bytes) -> list[tuple[str, str]]:
    """The ``(module, name)`` of every global a pickle refers to, read from its opcodes (nothing is run).

    A global whose name the opcodes do not spell out (built on the stack)
    comes back as ``("?", "?")``.  Raises ``ValueError`` for bytes that are not
    a pickle.
    """
    out, recent, memo = [], [], {}
    try:
        for op, arg, _ in pickletools.genops(blob):
            name = op.name
            if name in ("GLOBAL", "INST"):
                mod, _, attr = str(arg).partition(" ")
                out.append((mod, attr))
                recent.append(None)
            elif name == "STACK_GLOBAL":
                mod, attr = (recent[-2], recent[-1]) if len(recent) >= 2 else (None, None)
                del recent[-2:]
                out.append((mod, attr) if isinstance(mod, str) and isinstance(attr, str) else _UNRESOLVED)
                recent.append(None)
            elif name in _STRING_OPS:
                recent.append(arg if isinstance(arg, str) else arg.decode("latin-1"))
            elif name in _MEMO_GET:
                recent.append(memo.get(arg))
            elif name == "MEMOIZE":
                memo[len(memo)] = recent[-1] if recent else None
            elif name in _MEMO_PUT:
                memo[arg] = recent[-1] if recent else None
            elif name not in _NO_PUSH:
                recent.append(None)
    except Exception as e:  # pickletools raises ValueError and others on bytes that are not a pickle
        raise ValueError(f"not a pickle ({type(e).__name__}: {e})") from None
    return out


def _allowed(mod: str, attr: str) -> bool:
    if (mod, attr) in ALLOWED_GLOBALS:
        return True
    return mod in ALLOWED_MODULES and attr.isidentifier() and not attr.startswith("_")


def check_data(path: Path, data: dict) -> None:
    """Refuse ``data`` (an SB3 zip's parsed record) when one of its pickles refers to code (module docstring)."""
    for key, val in data.items():
        if not (isinstance(val, dict) and ":serialized:" in val):
            continue
        try:
            blob = base64.b64decode(val[":serialized:"], validate=True)
            refs = globals_of(blob)
        except ValueError as e:
            raise NeedsPickle(f"{path}: entry {key!r} of its 'data' is not a readable pickle ({e})") from None
        bad = [f"{m}.{a}" for m, a in refs if not _allowed(m, a)]
        if bad:
            raise NeedsPickle(
                f"{path}: entry {key!r} of its 'data' is a pickle that calls {bad[0]}, which is "
                "not model data (a policy file may hold only arrays, spaces and SB3's own classes)"
            )


def read_zip(path: str | Path, what: str = "SB3") -> tuple[dict, dict, list[str]]:
    """``(data, policy_state_dict, members)`` of the SB3 zip ``path``, read as data (see the module docstring).

    ``what`` names the model kind in messages (``"SB3 PPO"``).  Raises
    ``ValueError`` for a file that is not such a zip, :class:`NeedsPickle`
    for one whose contents need unpickling.
    """
    import torch

    p = Path(path)
    try:
        with zipfile.ZipFile(p) as z:
            members = z.namelist()
            blobs = {m: z.read(m) for m in members if m == "data" or m.endswith(".pth")}
    except (zipfile.BadZipFile, OSError, RuntimeError) as e:  # RuntimeError: an encrypted member
        raise ValueError(f"{p}: cannot be loaded as an {what} model: not a readable zip ({e})") from None
    for m in ("data", "policy.pth"):
        if m not in blobs:
            raise ValueError(f"{p}: cannot be loaded as an {what} model: it has no {m!r} (members {members})")
    try:
        data = json.loads(blobs["data"].decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise ValueError(f"{p}: cannot be loaded as an {what} model: its 'data' is not JSON ({e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{p}: cannot be loaded as an {what} model: its 'data' is not a JSON object")
    check_data(p, data)
    state = None
    for m, blob in blobs.items():
        if not m.endswith(".pth"):
            continue
        try:
            obj = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
        except Exception as e:  # torch's restricted unpickler refuses globals it does not know
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise NeedsPickle(
                f"{p}: member {m!r} holds more than tensors; torch.load(weights_only=True) refused it ({first[:200]})"
            ) from None
        if m == "policy.pth":
            state = obj
    if not (
        isinstance(state, dict)
        and state
        and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items())
    ):
        raise ValueError(f"{p}: member 'policy.pth' is not a state_dict (a mapping of names to tensors)")
    return data, state, members


__all__ = ["ALLOWED_GLOBALS", "NeedsPickle", "check_data", "globals_of", "read_zip"]
