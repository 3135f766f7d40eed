"""A memory-safe pickle reader for ScenarioNet files: the pickle opcodes run by pcm_lite's own code.

Refusing unknown globals (what a restricted ``pickle.Unpickler`` does) stops code execution but is not enough:
the standard unpickler hands every array and dtype *state* to numpy, which trusts it (a dtype whose state
declares an object field turns raw file bytes into object pointers; a field offset past the item size reads
process memory), applies ``BUILD`` to any object (even an allowed function), hashes keys of any shape
(nested tuples shared through the memo hash in exponential time) and lets a small file reference one list
through the memo a trillion times, which ``np.asarray`` then expands. :class:`SafeUnpickler` therefore runs
the opcodes itself, for protocols 0 to 5:

* globals resolve only through ``find_class`` (here: none;
  :class:`pcm_lite.data.scenarionet.RestrictedUnpickler` allows pcm_lite's stand-ins of
  :data:`pcm_lite.data.safe_globals.SAFE_GLOBALS`), and arrays, dtypes and numpy scalars are rebuilt by
  pcm_lite from validated parts (:mod:`pcm_lite.data.safe_globals`); ``BUILD`` fills only an array or dtype
  this reader created;
* dict keys and set members must be atoms (str, bytes, int, float, bool, None, numpy scalars) or flat
  tuples of them, and an object fetched from the memo may not be changed afterwards (no cycles);
* budgets (:class:`pcm_lite.data.limits.ReadLimits`) on the unfolded element count and the estimated
  memory, relative to the file's size, and on the nesting depth, checked at every container the file
  builds, so a memo bomb stops within milliseconds. The unfolded size counts a shared object once per
  reference, as code that walks the result would.

Every problem raises :class:`pcm_lite.data.canonical.ScenarioFormatError` naming the source and the byte
offset (:class:`UnsafePickleError` for a refused global or opcode). The garbage collector is paused while a
file loads (nothing loaded can form a cycle, and a collection would walk every object of the process).
"""

from __future__ import annotations

import _compat_pickle
import codecs
import gc
import math
import pickletools
import re
import struct
from collections import defaultdict

import numpy as np

from pcm_lite.data.canonical import ScenarioFormatError
from pcm_lite.data.canonical import short_repr as _short
from pcm_lite.data.limits import DEFAULT_LIMITS, ReadLimits
from pcm_lite.data.safe_globals import (
    EMPTY_CONTAINER,
    SAFE_GLOBALS,
    Pending,
    StandIn,
    UnsafePickleError,
    build_array,
    build_dtype,
    call_stand_in,
    dtype_ok,
    key_ok,
)

__all__ = ["SafeUnpickler", "UnsafePickleError"]

_OPNAME = {o.code.encode("latin-1")[0]: o.name for o in pickletools.opcodes}
_M32 = (1 << 32) - 1
_ATOM = (40 << 32) | 1  # packed (estimated bytes << 32 | elements) of an atom and the reference to it
_EMPTY = (EMPTY_CONTAINER, 1)  # (packed size, depth) of an empty container
_BIG = 64  # strings, bytes and ints at least this long are counted at their size
_STR = {str}
_is_str = str.__instancecheck__
_U32, _I32 = struct.Struct("<I").unpack_from, struct.Struct("<i").unpack_from
_F64 = struct.Struct(">d").unpack_from
_NDARRAY = SAFE_GLOBALS[("numpy", "ndarray")]
#: numpy's usual array BUILD state: MARK 1 <shape of 1-3 dims> [MEMOIZE] <dtype fetched> <fortran> <bytes>
_STATE_RE = rb"\(K\x01((?:K.|M..){1,3})([\x85-\x87])(\x94?)(?:h(.)|j(....))([\x88\x89])(?:C(.)|B(....))"
_STATE = re.compile(_STATE_RE, re.S)
#: numpy's usual array pickle after the fetched _reconstruct: its (ndarray, (0,), b'b') REDUCE, then the state
_ARRAY = re.compile(rb"(?:h(.)|j(....))K\x00\x85(\x94?)(?:h(.)|j(....))\x87(\x94?)R(\x94?)" + _STATE_RE, re.S)


def _line(data: bytes, p: int) -> tuple[bytes, int]:
    end = data.index(b"\n", p)
    return data[p:end], end + 1


def _chunk(data: bytes, p: int, k: int) -> tuple[bytes, int]:
    if p + k > len(data) or k < 0:
        raise EOFError(f"{k} bytes announced, {len(data) - p} left")
    return data[p : p + k], p + k


class SafeUnpickler:
    """Load one pickle with pcm_lite's opcode interpreter (module docstring); ``load()`` returns the object.

    ``file``: a binary file object or the bytes themselves; ``source`` names it in errors; ``limits``: the
    :class:`~pcm_lite.data.limits.ReadLimits` budgets, scaled by ``size`` (default: the length of the data).
    """

    def __init__(self, file, *, source: str = "<pickle>", limits: ReadLimits | None = None,
                 size: int | None = None) -> None:
        self._file, self.source, self.limits = file, source, limits or DEFAULT_LIMITS
        self._size, self._proto = size, 0

    def python3_name(self, module: str, name: str) -> tuple[str, str]:
        """``(module, name)`` with Python 2 names (``__builtin__.set``, ...) mapped as pickle's fix_imports
        does, under protocols 0-2."""
        if self._proto < 3:
            module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
            module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        return module, name

    def find_class(self, module: str, name: str) -> object:
        """Resolve a global the file names: this interpreter alone allows none (a subclass such as
        :class:`pcm_lite.data.scenarionet.RestrictedUnpickler` returns stand-ins of
        :data:`pcm_lite.data.safe_globals.SAFE_GLOBALS`)."""
        raise UnsafePickleError(f"{self.source}: refused global {module}.{name}: no global is allowed here")

    def persistent_load(self, pid: object) -> object:
        """Persistent ids are never used by ScenarioNet: refuse them."""
        raise UnsafePickleError(f"{self.source}: refused persistent id {_short(pid)}")

    def load(self) -> object:
        """Run the pickle; every problem raises :class:`ScenarioFormatError` naming the source."""
        data = bytes(self._file if isinstance(self._file, (bytes, bytearray)) else self._file.read())
        size = len(data) if self._size is None else self._size
        self._elements = min(self.limits.elements_for(size), 1 << 31)  # fits the packed count
        self._bytes = self.limits.bytes_for(size)
        paused = gc.isenabled()
        gc.disable()
        try:
            return self._run(data)
        finally:
            if paused:
                gc.enable()

    # ------------------------------------------------------------------------------------------------------

    def _refuse(self, pos: int, op: int, what: str) -> UnsafePickleError:
        return UnsafePickleError(f"{self.source}: byte {pos} ({_OPNAME.get(op, hex(op))}): {what}")

    def _run(self, data: bytes) -> object:  # noqa: C901 -- one loop over the opcodes is the fast form
        n, src = len(data), self.source
        max_el, max_by, max_depth = self._elements, self._bytes, self.limits.max_depth
        stack: list = []
        metastack: list = []
        memo: dict = {}
        sealed: set = set()  # ids of objects fetched from the memo or duplicated: no longer changeable
        info: dict = {}  # id -> (packed unfolded size, depth) of containers, arrays and large payloads
        alive: list = []  # keeps every object in ``info`` alive, so that its id is never reused
        dtypes_ok: set = set()  # ids of the dtypes (in the memo, so alive) that passed the checks
        small = max_by > 2 * n + 4096 and max_el > 16  # one array's bytes can never break the budgets
        unbuilt = 0
        append, seal, info_get, keep = stack.append, sealed.add, info.get, alive.append
        unpack = struct.unpack_from

        def register(obj, packed, depth):
            if depth > max_depth:
                raise ScenarioFormatError(f"{src}: containers nested deeper than {max_depth} levels: refused")
            if (packed & _M32) > max_el or (packed >> 32) > max_by:
                raise ScenarioFormatError(
                    f"{src}: builds more than a file of its size may ({packed & _M32} elements, "
                    f"~{packed >> 32} bytes unfolded; at most {max_el} elements, {max_by} bytes): a memo "
                    f"bomb or a corrupt file, refused")
            info[id(obj)] = (packed, depth)
            keep(obj)

        def check_keys(keys):
            if set(map(type, keys)) - _STR:  # (C loops: the common all-str case costs no Python loop)
                for x in keys:
                    if not key_ok(x):
                        raise ValueError(f"a dict key or set member must be an atom, got {_short(x)}")

        def tally(p, d, items):
            """Add the sizes of ``items`` to a container's ``(p, d)``; check the budgets."""
            for x in items:
                w = info_get(id(x))
                if w is None:
                    p += _ATOM
                else:
                    p += w[0]
                    if w[1] >= d:
                        d = w[1] + 1
            if d > max_depth or (p & _M32) > max_el or (p >> 32) > max_by:
                register(None, p, d)
            return p, d

        def add(target, kinds, keys, values):
            """Check a SETITEMS/APPENDS/ADDITEMS target and its new items; update its size."""
            if target.__class__ not in kinds:
                raise ValueError(f"adds items to a {type(target).__name__}")
            if id(target) in sealed:
                raise ValueError("changes an object after sharing it through the memo (a cycle?): refused")
            if keys:
                check_keys(keys)
            p, d = info[id(target)]
            info[id(target)] = tally(p + _ATOM * len(keys), d, values)

        def container(o, items):
            """Register a container built from ``items``."""
            info[id(o)] = tally(EMPTY_CONTAINER, 1, items)
            keep(o)

        def fast_array(p, pending):
            """numpy's usual array pickle from byte ``p`` in one step (:data:`_ARRAY` after a fetched
            ``_reconstruct`` when ``pending`` is None, else :data:`_STATE` after its REDUCE): the same checks
            and side effects as the opcodes; the position after the BUILD, or 0 (nothing done)."""
            m = (_STATE if pending else _ARRAY).match(data, p)
            if m is None:
                return 0
            g = m.groups()
            if pending is None:
                nd = memo.get(g[0][0] if g[0] else _U32(g[1])[0])
                b = memo.get(g[3][0] if g[3] else _U32(g[4])[0])
                if nd is not _NDARRAY or b.__class__ is not bytes or b != b"b":
                    return 0
            spec, tup, m_shape, dt_short, dt_long, fortran, k_short, k_long = g[-8:]
            k = k_short[0] if k_short else _U32(k_long)[0]
            start = m.end()
            end = start + k
            if end + 3 > n:
                return 0
            m_raw = data[end] == 0x94
            q = end + m_raw
            m_state = data[q + 1] == 0x94
            if data[q] != 0x74 or data[q + 1 + m_state] != 0x62:  # TUPLE [MEMOIZE] BUILD
                return 0
            if len(spec) == 2 * (tup[0] - 0x84):  # every dim a BININT1
                shape = tuple(spec[1::2])
            else:
                dims, i = [], 0
                while i < len(spec):
                    dims.append(spec[i + 1] if spec[i] == 0x4B else spec[i + 1] | spec[i + 2] << 8)
                    i += 2 if spec[i] == 0x4B else 3
                shape = tuple(dims)
                if len(shape) != tup[0] - 0x84:
                    return 0
            dt = memo.get(dt_short[0] if dt_short else _U32(dt_long)[0])
            if id(dt) not in dtypes_ok:  # (every dtype here came from build_dtype; checked once more)
                if not isinstance(dt, np.dtype) or not dtype_ok(dt) or not dt.isnative:
                    return 0
                dtypes_ok.add(id(dt))
            if math.prod(shape) * dt.itemsize != k or not small:
                return 0  # the general loop raises the error (or checks the budgets of a tiny one)
            raw = data[start:end]
            out = np.ndarray(shape, dt, bytearray(raw), order="F" if fortran == b"\x88" else "C")
            if pending is None:  # the side effects of the skipped opcodes, in their order
                seal(id(nd))
                zero = (0,)
                if g[2]:
                    memo[len(memo)] = zero
                seal(id(b))
                if g[5]:
                    memo[len(memo)] = (nd, zero, b)
                if g[6]:
                    memo[len(memo)] = out  # the REDUCE's pending array, replaced by BUILD's result
            else:
                for key in pending.keys:
                    if memo.get(key) is pending:
                        memo[key] = out
                pending.kind, pending.keys = "built", ()
            if m_shape:
                memo[len(memo)] = shape
            seal(id(dt))
            if m_raw:
                memo[len(memo)] = raw
            if m_state:
                memo[len(memo)] = state = (1, shape, dt, fortran == b"\x88", raw)
            raw_w = _ATOM
            if k >= _BIG:  # within the budgets (``small``): raw is a part of this file
                raw_w = ((49 + k) << 32) | 1
                info[id(raw)] = (raw_w, 0)
                keep(raw)
            if m_state:  # registered as the general loop would (it holds the shape tuple)
                info[id(state)] = (EMPTY_CONTAINER + 4 * _ATOM + raw_w, 1)
                keep(state)
            info[id(out)] = (((112 + k) << 32) | 1, 0)
            keep(out)
            stack[-1] = out
            return q + 2 + m_state

        pos, op = 0, -1
        try:
            while True:
                op = data[pos]
                pos += 1
                if op == 0x6A or op == 0x68:  # LONG_BINGET, BINGET (the commonest opcodes once fused)
                    if op == 0x6A:
                        o = memo[_U32(data, pos)[0]]
                        pos += 4
                    else:
                        o = memo[data[pos]]
                        pos += 1
                    append(o)
                    c = o.__class__
                    if c is not str:  # (a string cannot change: no need to seal it)
                        seal(id(o))
                        if c is StandIn and o.kind == "reconstruct":  # an array: try it in one step
                            end = fast_array(pos, None)
                            if end:
                                pos = end
                elif op == 0x94:  # MEMOIZE
                    o = stack[-1]
                    memo[len(memo)] = o
                    if o.__class__ is Pending:
                        o.keys.append(len(memo) - 1)
                elif op == 0x4B:  # BININT1
                    append(data[pos])
                    pos += 1
                elif op == 0x8C:  # SHORT_BINUNICODE
                    k = data[pos]
                    end = pos + 1 + k
                    if end > n:
                        raise EOFError(f"{k} bytes announced, {n - pos - 1} left")
                    o = str(data[pos + 1 : end], "utf-8", "surrogatepass")
                    pos = end
                    append(o)
                    if k >= _BIG:
                        register(o, ((49 + k) << 32) | 1, 0)
                    if data[pos] == 0x94:  # the MEMOIZE that nearly always follows, without a loop turn
                        memo[len(memo)] = o
                        pos += 1
                elif op == 0x28:  # MARK
                    metastack.append(stack)
                    stack = []
                    append = stack.append
                    if len(metastack) > max_depth + 16:  # marks open deeper than any nesting allowed
                        register(None, 0, max_depth + 1)
                elif op == 0x85 or op == 0x86 or op == 0x87:  # TUPLE1, TUPLE2, TUPLE3
                    k = op - 0x84
                    if len(stack) < k:
                        raise IndexError("tuple from a short stack")
                    o = tuple(stack[-k:])
                    del stack[-k:]
                    append(o)
                    for x in o:  # a tuple of atoms counts as an atom (one that holds a tuple does not)
                        if x.__class__ is tuple or id(x) in info:
                            container(o, o)
                            break
                    if data[pos] == 0x94:
                        memo[len(memo)] = o
                        pos += 1
                elif op == 0x89 or op == 0x88:  # NEWFALSE, NEWTRUE
                    append(op == 0x88)
                elif op == 0x4E:  # NONE
                    append(None)
                elif op == 0x7D or op == 0x5D or op == 0x8F:  # EMPTY_DICT, EMPTY_LIST, EMPTY_SET
                    o = {} if op == 0x7D else ([] if op == 0x5D else set())
                    append(o)
                    info[id(o)] = _EMPTY
                    keep(o)
                    if data[pos] == 0x94:
                        memo[len(memo)] = o
                        pos += 1
                elif op == 0x75 or op == 0x65 or op == 0x90:  # SETITEMS, APPENDS, ADDITEMS
                    items = stack
                    stack = metastack.pop()
                    append = stack.append
                    target = stack[-1]
                    if op == 0x75:
                        keys, values = items[::2], items[1::2]
                        if len(keys) != len(values):
                            raise ValueError("SETITEMS with an odd number of items")
                        tc = target.__class__
                        if (tc is not dict and tc is not defaultdict) or id(target) in sealed \
                                or not all(map(_is_str, keys)):
                            add(target, (dict, defaultdict), keys, values)  # the checks, the errors
                        else:  # (add() inlined: the commonest container op)
                            p, d = info[id(target)]
                            p += _ATOM * len(keys)
                            for x in values:
                                w = info_get(id(x))
                                if w is None:
                                    p += _ATOM
                                else:
                                    p += w[0]
                                    if w[1] >= d:
                                        d = w[1] + 1
                            if d > max_depth or (p & _M32) > max_el or (p >> 32) > max_by:
                                register(target, p, d)
                            info[id(target)] = (p, d)
                        target.update(zip(keys, values))
                    elif op == 0x65:
                        add(target, (list,), (), items)
                        target.extend(items)
                    else:
                        add(target, (set,), items, ())
                        target.update(items)
                elif op == 0x52:  # REDUCE
                    args = stack.pop()
                    func = stack[-1]
                    if func.__class__ is not StandIn:
                        raise self._refuse(pos - 1, op, f"calls {_short(func)}: only allowed globals may be")
                    if args.__class__ is not tuple:
                        raise ValueError(f"REDUCE arguments must be a tuple, got {_short(args)}")
                    o, w = call_stand_in(func, args, info)
                    if w is not None:
                        register(o, *w)
                    stack[-1] = o
                    if o.__class__ is Pending:
                        unbuilt += 1
                        if o.kind == "array":  # the common array layout, read in one step
                            if data[pos] == 0x94:
                                o.keys.append(len(memo))
                                memo[len(memo)] = o
                                pos += 1
                            end = fast_array(pos, o)
                            if end:
                                pos = end
                                unbuilt -= 1
                elif op == 0x62:  # BUILD
                    state = stack.pop()
                    o = stack[-1]
                    if o.__class__ is not Pending or o.kind == "built":
                        what = o.name if o.__class__ is StandIn else _short(o)
                        raise self._refuse(pos - 1, op, f"BUILD on {what}: BUILD may only fill an array or "
                                                        "dtype this reader created")
                    if id(o) in sealed:
                        raise ValueError("BUILD on an array or dtype after sharing it: refused")
                    if o.kind == "dtype":
                        out = build_dtype(o, state)
                    else:
                        out = build_array(state)
                        register(out, ((112 + out.nbytes) << 32) | 1, 0)
                    for key in o.keys:
                        if memo.get(key) is o:
                            memo[key] = out
                    stack[-1] = out
                    o.kind, o.keys = "built", ()
                    unbuilt -= 1
                elif op == 0x47:  # BINFLOAT
                    append(_F64(data, pos)[0])
                    pos += 8
                elif op == 0x4D or op == 0x4A:  # BININT2, BININT
                    if op == 0x4D:
                        append(data[pos] | data[pos + 1] << 8)
                        pos += 2
                    else:
                        append(_I32(data, pos)[0])
                        pos += 4
                elif op == 0x74 or op == 0x6C or op == 0x64 or op == 0x91:  # TUPLE, LIST, DICT, FROZENSET
                    items = stack
                    stack = metastack.pop()
                    append = stack.append
                    if op == 0x74:
                        o = tuple(items)
                    elif op == 0x6C:
                        o = items
                    else:
                        keys = items[::2] if op == 0x64 else items
                        if op == 0x64 and len(items) % 2:
                            raise ValueError("DICT with an odd number of items")
                        check_keys(keys)
                        o = dict(zip(keys, items[1::2])) if op == 0x64 else frozenset(items)
                    append(o)
                    if op == 0x64 or op == 0x6C or any(x.__class__ is tuple or id(x) in info for x in items):
                        container(o, items)
                elif op == 0x61 or op == 0x73:  # APPEND, SETITEM
                    k = 1 if op == 0x61 else 2
                    if len(stack) < k + 1:
                        raise IndexError("APPEND or SETITEM on a short stack")
                    items = stack[-k:]
                    del stack[-k:]
                    if op == 0x61:
                        add(stack[-1], (list,), (), items)
                        stack[-1].append(items[0])
                    else:
                        add(stack[-1], (dict, defaultdict), items[:1], items[1:])
                        stack[-1][items[0]] = items[1]
                elif op == 0x71 or op == 0x72 or op == 0x70:  # BINPUT, LONG_BINPUT, PUT
                    if op == 0x71:
                        key = data[pos]
                        pos += 1
                    elif op == 0x72:
                        key = unpack("<I", data, pos)[0]
                        pos += 4
                    else:
                        text, pos = _line(data, pos)
                        key = int(text)
                    o = stack[-1]
                    memo[key] = o
                    if o.__class__ is Pending:
                        o.keys.append(key)
                elif op == 0x67:  # GET
                    text, pos = _line(data, pos)
                    o = memo[int(text)]
                    append(o)
                    seal(id(o))
                elif op == 0x95:  # FRAME: the frame's opcodes simply follow
                    unpack("<Q", data, pos)
                    pos += 8
                elif op == 0x58 or op == 0x8D:  # BINUNICODE, BINUNICODE8
                    k = unpack("<I" if op == 0x58 else "<Q", data, pos)[0]
                    raw, pos = _chunk(data, pos + (4 if op == 0x58 else 8), k)
                    o = str(raw, "utf-8", "surrogatepass")
                    append(o)
                    if k >= _BIG:
                        register(o, ((49 + k) << 32) | 1, 0)
                elif op in (0x43, 0x42, 0x8E, 0x96, 0x55, 0x54):
                    # SHORT_BINBYTES, BINBYTES, BINBYTES8, BYTEARRAY8, SHORT_BINSTRING, BINSTRING
                    width = {0x43: 1, 0x42: 4, 0x8E: 8, 0x96: 8, 0x55: 1, 0x54: 4}[op]
                    k = data[pos] if width == 1 else unpack({4: "<i", 8: "<Q"}[width], data, pos)[0]
                    raw, pos = _chunk(data, pos + width, k)
                    o = raw.decode("latin-1") if op in (0x55, 0x54) else raw  # Python 2 str: latin-1
                    o = bytearray(o) if op == 0x96 else o
                    append(o)
                    if k >= _BIG:
                        register(o, ((49 + k) << 32) | 1, 0)
                elif op == 0x93:  # STACK_GLOBAL
                    name, module = stack.pop(), stack.pop()
                    if name.__class__ is not str or module.__class__ is not str:
                        raise ValueError("STACK_GLOBAL needs two strings")
                    append(self.find_class(module, name))
                elif op == 0x63:  # GLOBAL
                    module, pos = _line(data, pos)
                    name, pos = _line(data, pos)
                    append(self.find_class(module.decode("utf-8"), name.decode("utf-8")))
                elif op == 0x29:  # EMPTY_TUPLE
                    append(())
                elif op == 0x8A or op == 0x8B:  # LONG1, LONG4
                    k = data[pos] if op == 0x8A else unpack("<i", data, pos)[0]
                    raw, pos = _chunk(data, pos + (1 if op == 0x8A else 4), k)
                    o = int.from_bytes(raw, "little", signed=True)
                    append(o)
                    if k >= _BIG:
                        register(o, ((28 + k) << 32) | 1, 0)
                elif op == 0x49 or op == 0x4C:  # INT, LONG (text)
                    text, pos = _line(data, pos)
                    if op == 0x49 and text in (b"00", b"01"):
                        append(text == b"01")
                    else:
                        append(int(text[:-1] if text.endswith(b"L") else text))
                elif op == 0x46:  # FLOAT (text)
                    text, pos = _line(data, pos)
                    append(float(text))
                elif op == 0x56 or op == 0x53:  # UNICODE, STRING (text; STRING quoted, read as latin-1)
                    text, pos = _line(data, pos)
                    if op == 0x56:
                        o = str(text, "raw-unicode-escape")
                    elif len(text) < 2 or text[0] != text[-1] or text[:1] not in (b"'", b'"'):
                        raise ValueError("STRING opcode argument must be quoted")
                    else:
                        o = codecs.escape_decode(text[1:-1])[0].decode("latin-1")
                    append(o)
                    if len(o) >= _BIG:
                        register(o, ((49 + len(o)) << 32) | 1, 0)
                elif op == 0x30 or op == 0x31:  # POP, POP_MARK (POP on an empty stack pops the mark)
                    if op == 0x30 and stack:
                        stack.pop()
                    else:
                        stack = metastack.pop()
                        append = stack.append
                elif op == 0x32:  # DUP
                    append(stack[-1])
                    seal(id(stack[-1]))
                elif op == 0x80:  # PROTO
                    self._proto = data[pos]
                    pos += 1
                    if self._proto > 5:
                        raise self._refuse(pos - 2, op, f"unsupported pickle protocol {self._proto}")
                elif op == 0x98:  # READONLY_BUFFER
                    if isinstance(stack[-1], bytearray):
                        stack[-1] = bytes(stack[-1])
                elif op == 0x2E:  # STOP
                    if unbuilt:
                        raise ValueError(f"{unbuilt} array(s) or dtype(s) never got their data (no BUILD)")
                    out = stack.pop()
                    if out.__class__ is Pending:
                        raise ValueError("the top level is an unfinished array or dtype")
                    return out
                elif op in (0x50, 0x51):  # PERSID, BINPERSID
                    self.persistent_load("<persistent id>")
                elif op == 0x69:  # INST: check the global first, so that the message names it
                    module, pos = _line(data, pos)
                    name, pos = _line(data, pos)
                    self.find_class(module.decode("utf-8"), name.decode("utf-8"))
                    raise self._refuse(pos, op, "INST builds class instances; ScenarioNet files never do")
                else:  # OBJ, NEWOBJ, NEWOBJ_EX, EXT1/2/4, NEXT_BUFFER and unknown bytes
                    if op in _OPNAME:
                        raise self._refuse(pos - 1, op, "an opcode ScenarioNet files never need: refused")
                    raise ValueError(f"invalid opcode byte {op:#04x}")
        except ScenarioFormatError:
            raise
        except (IndexError, EOFError, struct.error, KeyError, UnicodeError) as exc:
            raise ScenarioFormatError(
                f"{src}: truncated or corrupt pickle ({n} bytes): ends or breaks at byte {pos} "
                f"({_OPNAME.get(op, '?')}): {type(exc).__name__}: {exc}", file=src) from None
        except MemoryError:  # within the budgets: the machine, not the file (never cached as a skip)
            raise ScenarioFormatError(f"{src}: out of memory while unpickling ({n} bytes) at byte {pos}",
                                      file=src, reason="out_of_memory") from None
        except (ValueError, TypeError, AttributeError, OverflowError, RecursionError) as exc:
            what = "" if type(exc) is ValueError else f"{type(exc).__name__}: "
            raise ScenarioFormatError(
                f"{src}: refused, not a ScenarioNet pickle pcm_lite can read safely: byte {pos - 1} "
                f"({_OPNAME.get(op, '?')}): {what}{exc}", file=src) from None
