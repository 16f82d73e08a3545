"""EPC Gen2 reader commands: bit layouts, builders, EBV, CRCs and a parser.

Bits are numpy uint8 arrays of 0/1, MSB first, in transmission order (``bits_str`` /
``as_bits`` convert from/to '0'/'1' text). Layouts (``../shared/docs/phy-reference.md`` s. 1):

=============  ==============================================================================
Query (22)     1000 | DR(1) | M(2) | TRext(1) | Sel(2) | Session(2) | Target(1) | Q(4) | CRC-5
QueryRep (4)   00 | Session(2)
QueryAdjust(9) 1001 | Session(2) | UpDn(3: 110 = Q+1, 000 = unchanged, 011 = Q-1)
ACK (18)       01 | RN16
NAK (8)        11000000
Req_RN (40)    11000001 | RN16 | CRC-16
Read (>=58)    11000010 | MemBank(2) | WordPtr(EBV) | WordCount(8) | RN16 | CRC-16
Select (>=45)  1010 | Target(3) | Action(3) | MemBank(2) | Pointer(EBV) | Length(8) | Mask(Length)
               | Truncate(1) | CRC-16
=============  ==============================================================================

DR bit: 0 -> DR = 8, 1 -> DR = 64/3. M bits: 00 FM0, 01 Miller-2, 10 Miller-4, 11 Miller-8.
Target (Query): 0 = A, 1 = B. Select Target: 0-3 = inventoried flag of S0-S3, 4 = SL.
CRC-5 (Query) and CRC-16 (ones' complement CCITT) come from :mod:`dsp.crc`.

:func:`parse_command` identifies a command from a decoded bit string by its prefix and
its length (the parser never guesses: a string that fits no layout is "unknown") and
validates the CRC. :func:`query_link` turns a Query plus measured RTcal/TRcal into the
link parameters a reply decoder needs.
"""

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np

from .. import crc as _crc
from . import timing as _timing

BitsLike = Union[str, Sequence[int], np.ndarray]

ENCODING_BY_M = {1: "FM0", 2: "M2", 4: "M4", 8: "M8"}
M_BY_CODE = (1, 2, 4, 8)
#: the shortest reader command (QueryRep) has 4 bits
MIN_COMMAND_BITS = 4
UPDN_CODES = {+1: 0b110, 0: 0b000, -1: 0b011}
UPDN_BY_CODE = {v: k for k, v in UPDN_CODES.items()}
SELECT_TARGETS = ("S0", "S1", "S2", "S3", "SL", "RFU5", "RFU6", "RFU7")
MEMBANKS = ("RFU", "EPC", "TID", "User")


# --------------------------------------------------------------------------- bit helpers
def as_bits(bits: BitsLike) -> np.ndarray:
    """'0'/'1' text or a 0/1 sequence -> uint8 array. Raises ValueError for other symbols."""
    if isinstance(bits, str):
        s = bits.replace(" ", "").replace("|", "")
        if s.strip("01"):
            raise ValueError(f"bit string holds characters other than 0/1: {bits!r}")
        return np.frombuffer(s.encode("ascii"), dtype=np.uint8) - ord("0")
    b = np.asarray(bits).astype(np.uint8).ravel()
    if b.size and b.max() > 1:
        raise ValueError("bits must be 0 or 1")
    return b


def bits_str(bits: BitsLike) -> str:
    """Bits as '0'/'1' text."""
    if isinstance(bits, str):
        return bits_str(as_bits(bits))
    b = np.asarray(bits).astype(np.uint8).ravel()
    if b.size and b.max() > 1:
        raise ValueError("bits must be 0 or 1")
    return (b + ord("0")).tobytes().decode("ascii")


def _u(value: int, n: int, what: str) -> np.ndarray:
    value = int(value)
    if not 0 <= value < (1 << n):
        raise ValueError(f"{what}={value} does not fit in {n} bits")
    return _crc.int_to_bits(value, n)


# --------------------------------------------------------------------------- EBV
def ebv_encode(value: int) -> np.ndarray:
    """Extensible bit vector: 7-bit groups MSB first, each led by 1 except the last (led by 0)."""
    value = int(value)
    if value < 0:
        raise ValueError("EBV value must be >= 0")
    groups = []
    while True:
        groups.append(value & 0x7F)
        value >>= 7
        if not value:
            break
    groups.reverse()
    out = []
    for i, g in enumerate(groups):
        out.append(1 if i < len(groups) - 1 else 0)
        out.extend(_crc.int_to_bits(g, 7).tolist())
    return np.array(out, dtype=np.uint8)


def ebv_decode(bits: BitsLike, pos: int = 0) -> Tuple[int, int]:
    """Decode an EBV starting at ``bits[pos]``; returns (value, position after it).

    Raises ValueError when the bits end inside the EBV.
    """
    b = as_bits(bits)
    value = 0
    while True:
        if pos + 8 > b.size:
            raise ValueError("bits end inside an EBV")
        ext = int(b[pos])
        value = (value << 7) | _crc.bits_to_int(b[pos + 1:pos + 8])
        pos += 8
        if not ext:
            return value, pos


def with_crc16(bits: np.ndarray) -> np.ndarray:
    """``bits`` followed by their Gen2 CRC-16 (ones' complement CCITT, 16 bits)."""
    return np.concatenate([bits, _crc.int_to_bits(_crc.crc16_gen2(bits), 16)])


# --------------------------------------------------------------------------- commands
@dataclass(frozen=True)
class Query:
    """Query. ``dr``: 8 or 64/3; ``m``: 1 (FM0), 2, 4, 8; ``target``: "A" or "B"; ``q``: 0-15."""

    dr: float = 8.0
    m: int = 1
    trext: bool = False
    sel: int = 0
    session: int = 0
    target: str = "A"
    q: int = 4
    NAME = "Query"

    def payload(self) -> np.ndarray:
        """The first 17 bits (everything the CRC-5 covers)."""
        dr_bit = 0 if _timing.dr_value(self.dr) == _timing.DR_8 else 1
        if self.m not in M_BY_CODE:
            raise ValueError(f"Query M={self.m} is not 1, 2, 4 or 8")
        if self.target not in ("A", "B"):
            raise ValueError(f"Query target {self.target!r} is not 'A' or 'B'")
        return np.concatenate([
            as_bits("1000"), [dr_bit], _u(M_BY_CODE.index(self.m), 2, "M"), [int(bool(self.trext))],
            _u(self.sel, 2, "Sel"), _u(self.session, 2, "Session"), [0 if self.target == "A" else 1],
            _u(self.q, 4, "Q")]).astype(np.uint8)

    def bits(self) -> np.ndarray:
        p = self.payload()
        return np.concatenate([p, _crc.int_to_bits(_crc.crc5_gen2(p), 5)])


@dataclass(frozen=True)
class QueryRep:
    session: int = 0
    NAME = "QueryRep"

    def bits(self) -> np.ndarray:
        return np.concatenate([as_bits("00"), _u(self.session, 2, "Session")])


@dataclass(frozen=True)
class QueryAdjust:
    """``updn``: +1 (Q+1), 0 (unchanged) or -1 (Q-1)."""

    session: int = 0
    updn: int = 0
    NAME = "QueryAdjust"

    def bits(self) -> np.ndarray:
        if self.updn not in UPDN_CODES:
            raise ValueError(f"QueryAdjust updn={self.updn} is not -1, 0 or +1")
        return np.concatenate([as_bits("1001"), _u(self.session, 2, "Session"),
                               _u(UPDN_CODES[self.updn], 3, "UpDn")])


@dataclass(frozen=True)
class Ack:
    rn16: int = 0
    NAME = "ACK"

    def bits(self) -> np.ndarray:
        return np.concatenate([as_bits("01"), _u(self.rn16, 16, "RN16")])


@dataclass(frozen=True)
class Nak:
    NAME = "NAK"

    def bits(self) -> np.ndarray:
        return as_bits("11000000")


@dataclass(frozen=True)
class ReqRN:
    rn16: int = 0
    NAME = "Req_RN"

    def bits(self) -> np.ndarray:
        return with_crc16(np.concatenate([as_bits("11000001"), _u(self.rn16, 16, "RN16")]))


@dataclass(frozen=True)
class Read:
    """Read. ``membank``: 0-3 (RFU/EPC/TID/User); ``wordptr`` (EBV); ``wordcount``: 0-255 (0 = all)."""

    membank: int = 1
    wordptr: int = 0
    wordcount: int = 0
    rn16: int = 0
    NAME = "Read"

    def bits(self) -> np.ndarray:
        return with_crc16(np.concatenate([
            as_bits("11000010"), _u(self.membank, 2, "MemBank"), ebv_encode(self.wordptr),
            _u(self.wordcount, 8, "WordCount"), _u(self.rn16, 16, "RN16")]))


@dataclass(frozen=True)
class Select:
    """Select. ``target``: 0-3 = S0-S3 inventoried flag, 4 = SL; ``action``: 0-7; ``membank``:
    0-3; ``pointer``: first mask bit address (EBV); ``mask``: the mask bits ('0'/'1' text);
    its length is the Length field (0-255); ``truncate``: 0/1."""

    target: int = 4
    action: int = 0
    membank: int = 1
    pointer: int = 32
    mask: str = ""
    truncate: bool = False
    NAME = "Select"

    def bits(self) -> np.ndarray:
        m = as_bits(self.mask)
        return with_crc16(np.concatenate([
            as_bits("1010"), _u(self.target, 3, "Target"), _u(self.action, 3, "Action"),
            _u(self.membank, 2, "MemBank"), ebv_encode(self.pointer), _u(m.size, 8, "Length"),
            m, [int(bool(self.truncate))]]).astype(np.uint8))


Command = Union[Query, QueryRep, QueryAdjust, Ack, Nak, ReqRN, Read, Select]


# --------------------------------------------------------------------------- parser
@dataclass(frozen=True)
class ParsedCommand:
    """A decoded command: ``name`` (see :mod:`sdr_reader.gen2.records`), ``fields`` (ordered
    dict of decoded fields, see :func:`parse_command`), ``crc_ok`` (None when the command has
    no CRC), ``command`` (the builder dataclass, None when unknown or the CRC fails), ``bits``."""

    name: str
    fields: Dict[str, Any]
    crc_ok: Optional[bool]
    command: Optional[Any]
    bits: str

    def field_pairs(self) -> Tuple[Tuple[str, Any], ...]:
        return tuple(self.fields.items())


def _int(b: np.ndarray, i: int, n: int) -> int:
    return _crc.bits_to_int(b[i:i + n])


def _parse_query(b):
    f = OrderedDict()
    dr_code = int(b[4])
    f["DR"] = _timing.DR_8 if dr_code == 0 else _timing.DR_64_3
    f["DR_code"] = dr_code
    m = M_BY_CODE[_int(b, 5, 2)]
    f["M"] = m
    f["encoding"] = ENCODING_BY_M[m]
    f["TRext"] = int(b[7])
    f["Sel"] = _int(b, 8, 2)
    f["Session"] = _int(b, 10, 2)
    f["Target"] = "AB"[int(b[12])]
    f["Q"] = _int(b, 13, 4)
    f["CRC5"] = _int(b, 17, 5)
    ok = _crc.crc5_gen2(b[:17]) == f["CRC5"]
    cmd = Query(dr=f["DR"], m=m, trext=bool(f["TRext"]), sel=f["Sel"], session=f["Session"],
                target=f["Target"], q=f["Q"]) if ok else None
    return f, ok, cmd


def _parse_select(b):
    f = OrderedDict()
    f["Target"] = _int(b, 4, 3)
    f["TargetName"] = SELECT_TARGETS[f["Target"]]
    f["Action"] = _int(b, 7, 3)
    f["MemBank"] = _int(b, 10, 2)
    ptr, pos = ebv_decode(b, 12)
    f["Pointer"] = ptr
    length = _int(b, pos, 8)
    pos += 8
    if pos + length + 1 + 16 != b.size:
        raise ValueError("length does not match the Select layout")
    f["Length"] = length
    f["Mask"] = bits_str(b[pos:pos + length])
    f["Truncate"] = int(b[pos + length])
    f["CRC16"] = _int(b, b.size - 16, 16)
    ok = _crc.crc16_gen2_ok(b)
    cmd = Select(target=f["Target"], action=f["Action"], membank=f["MemBank"], pointer=ptr,
                 mask=f["Mask"], truncate=bool(f["Truncate"])) if ok else None
    return f, ok, cmd


def _parse_read(b):
    f = OrderedDict()
    f["MemBank"] = _int(b, 8, 2)
    ptr, pos = ebv_decode(b, 10)
    if pos + 8 + 16 + 16 != b.size:
        raise ValueError("length does not match the Read layout")
    f["WordPtr"] = ptr
    f["WordCount"] = _int(b, pos, 8)
    f["RN16"] = _int(b, pos + 8, 16)
    f["CRC16"] = _int(b, b.size - 16, 16)
    ok = _crc.crc16_gen2_ok(b)
    cmd = Read(membank=f["MemBank"], wordptr=ptr, wordcount=f["WordCount"], rn16=f["RN16"]) if ok else None
    return f, ok, cmd


def parse_command(bits: BitsLike) -> ParsedCommand:
    """Identify and decode a reader command from its bits (prefix + exact length).

    ``fields`` per command (ints unless noted):

    * Query: DR (float, 8.0 or 21.333...), DR_code (0/1), M (1/2/4/8), encoding ("FM0",
      "M2", "M4", "M8"), TRext (0/1), Sel, Session (0-3), Target ("A"/"B"), Q, CRC5.
    * QueryRep: Session.  QueryAdjust: Session, UpDn (+1/0/-1; None for an invalid code),
      UpDn_code.  ACK: RN16.  NAK: none.  Req_RN: RN16, CRC16.
    * Read: MemBank, WordPtr, WordCount, RN16, CRC16.
    * Select: Target (0-7), TargetName ("S0".."SL"), Action, MemBank, Pointer, Length,
      Mask ('0'/'1' text), Truncate, CRC16.
    * unknown: nbits, and for 8-bit-prefix commands (11xxxxxx) the command code ``code``.

    ``crc_ok`` is None for commands without a CRC (QueryRep, QueryAdjust, ACK, NAK);
    a QueryAdjust with an invalid UpDn code has ``crc_ok`` None and ``command`` None.
    """
    b = as_bits(bits)
    n = b.size
    s = bits_str(b)
    try:
        if n == 4 and s.startswith("00"):
            f = OrderedDict(Session=_int(b, 2, 2))
            return ParsedCommand("QueryRep", f, None, QueryRep(f["Session"]), s)
        if n == 18 and s.startswith("01"):
            f = OrderedDict(RN16=_int(b, 2, 16))
            return ParsedCommand("ACK", f, None, Ack(f["RN16"]), s)
        if n == 22 and s.startswith("1000"):
            f, ok, cmd = _parse_query(b)
            return ParsedCommand("Query", f, ok, cmd, s)
        if n == 9 and s.startswith("1001"):
            code = _int(b, 6, 3)
            updn = UPDN_BY_CODE.get(code)
            f = OrderedDict(Session=_int(b, 4, 2), UpDn=updn, UpDn_code=code)
            cmd = QueryAdjust(f["Session"], updn) if updn is not None else None
            return ParsedCommand("QueryAdjust", f, None, cmd, s)
        if n >= 45 and s.startswith("1010"):
            f, ok, cmd = _parse_select(b)
            return ParsedCommand("Select", f, ok, cmd, s)
        if n == 8 and s == "11000000":
            return ParsedCommand("NAK", OrderedDict(), None, Nak(), s)
        if n == 40 and s.startswith("11000001"):
            f = OrderedDict(RN16=_int(b, 8, 16), CRC16=_int(b, 24, 16))
            ok = _crc.crc16_gen2_ok(b)
            return ParsedCommand("Req_RN", f, ok, ReqRN(f["RN16"]) if ok else None, s)
        if n >= 58 and s.startswith("11000010"):
            f, ok, cmd = _parse_read(b)
            return ParsedCommand("Read", f, ok, cmd, s)
    except ValueError:
        pass
    f = OrderedDict(nbits=n)
    if n >= 8 and s.startswith("11"):
        f["code"] = _int(b, 0, 8)
    return ParsedCommand("unknown", f, None, None, s)


# --------------------------------------------------------------------------- link parameters
@dataclass(frozen=True)
class LinkParameters:
    """What a Query tells the tags: DR, M, encoding, TRext, and (with measured RTcal/TRcal)
    BLF and the T1/T2/T4 timing (:class:`dsp.gen2.timing.LinkTiming`, seconds / Hz)."""

    dr: float
    m: int
    encoding: str
    trext: bool
    timing: _timing.LinkTiming

    @property
    def blf_hz(self) -> float:
        return self.timing.blf_hz


def query_link(query: Union[Query, ParsedCommand], rtcal_s: float, trcal_s: float) -> LinkParameters:
    """Link parameters of a Query (builder or parsed) given the preamble's RTcal and TRcal (s)."""
    if isinstance(query, ParsedCommand):
        if query.name != "Query":
            raise ValueError(f"link parameters need a Query, got {query.name}")
        dr, m, trext = query.fields["DR"], query.fields["M"], bool(query.fields["TRext"])
    else:
        dr, m, trext = query.dr, query.m, bool(query.trext)
    t = _timing.link_timing(dr, rtcal_s, trcal_s)
    return LinkParameters(dr=t.dr, m=m, encoding=ENCODING_BY_M[m], trext=trext, timing=t)
