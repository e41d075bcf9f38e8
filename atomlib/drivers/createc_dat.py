"""Createc STMAFM file and interface facts: ``.dat`` image files, the DAC/channel numbers of the COM API and
the scan frame in DAC counts (:class:`CreatecFrame`; the conventions are in :mod:`atomlib.drivers.createc`),
the record of a drag not sent (:func:`skipped_drag`).

Shared by the driver (:mod:`atomlib.drivers.createc`) and the simulator's fake STMAFM
(:mod:`atomlib.sim.twins`); nothing here talks to an instrument.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from atomlib.instrument import Manipulation, ScanRegion

__all__ = [
    "DAC_VOLT_PER_COUNT",
    "DAT_HEADER_BYTES",
    "DAT_MAGIC",
    "CreatecFrame",
    "DatFormatError",
    "DatImage",
    "moved_frame",
    "read_dat",
    "skipped_drag",
    "write_dat",
]

DAC_VOLT_PER_COUNT = 10.0 / 2**19
"""One XY DAC count in volts (2¹⁹ counts = 10 V)."""

SCANNING = 2
"""``scanstatus`` while a scan runs."""
CH_FORWARD_TOPO, CH_BACKWARD_TOPO = 1, 257
"""``scandata`` channels of forward and backward topography."""
UNIT_NM = 4
LATMAN_TIME, LATMAN_X, LATMAN_Y, LATMAN_CURRENT, LATMAN_TOPO = 0, 1, 2, 3, 15
"""``latmandata`` channels."""
LATMAN_UNIT_DEFAULT, LATMAN_UNIT_A, LATMAN_UNIT_NM = 0, 3, 4
"""``latmandata`` units used here (0 default: seconds for the time channel, 3 A, 4 nm)."""


# -- the scan frame in DAC counts ---------------------------------------------------------------------------


@dataclass(frozen=True)
class CreatecFrame:
    """The present scan frame and XY calibration, as the instrument reports them.

    ``offset_x_dac``/``offset_y_dac`` are ``OffsetX``/``OffsetY`` (DAC counts), ``length_x_A``/``length_y_A``
    the frame size in Å, ``gain_*`` the HV gains and ``piezo_*_A_per_V`` the piezo constants.
    """

    num_x: int
    num_y: int
    length_x_A: float
    length_y_A: float
    offset_x_dac: float
    offset_y_dac: float
    gain_x: float
    gain_y: float
    piezo_x_A_per_V: float
    piezo_y_A_per_V: float

    @property
    def A_per_dac_x(self) -> float:
        """Tip travel of one x DAC count, Å."""
        return DAC_VOLT_PER_COUNT * self.gain_x * self.piezo_x_A_per_V

    @property
    def A_per_dac_y(self) -> float:
        """Tip travel of one y DAC count, Å."""
        return DAC_VOLT_PER_COUNT * self.gain_y * self.piezo_y_A_per_V

    @property
    def offset_nm(self) -> np.ndarray:
        """Centre of the first scan line (instrument frame), nm."""
        return np.array([-self.offset_x_dac * self.A_per_dac_x, -self.offset_y_dac * self.A_per_dac_y]) / 10.0

    @property
    def size_nm(self) -> float:
        """Frame edge length (x), nm."""
        return self.length_x_A / 10.0

    @property
    def pitch_nm(self) -> float:
        """Pixel pitch, nm."""
        return self.size_nm / self.num_x

    @property
    def pixel_origin_nm(self) -> np.ndarray:
        """Where pixel coordinate (0, 0) lies: the first line's low-x end, nm."""
        off = self.offset_nm
        return np.array([off[0] - self.size_nm / 2, off[1]])

    @property
    def region(self) -> ScanRegion:
        """The frame as a ScanRegion (square pixels) whose pixel centres are the image pixels.

        One pixel convention for images and ``latmanip``: image pixel (i, j) is sampled where ``latmanip``
        pixel (i, j) is, ``pixel_origin_nm + (i, j) · pitch`` (the paper's ``pixel_to_nm``/``nm_to_pixel``),
        so the ScanRegion, whose column i lies at its low-x edge + (i + ½) · pitch, starts half a pixel
        before the pixel origin.
        """
        c = self.pixel_origin_nm + (self.size_nm - self.pitch_nm) / 2
        return ScanRegion((float(c[0]) + 0.0, float(c[1]) + 0.0), self.size_nm, self.num_x)

    def first_line_for(self, center_nm: Any) -> np.ndarray:
        """Where to put the first line's centre so that :attr:`region` is centred on ``center_nm``, nm."""
        c = np.asarray(center_nm, dtype=float)
        return np.array([c[0] + self.pitch_nm / 2, c[1] - (self.size_nm - self.pitch_nm) / 2])

    def to_pixels(self, p_nm: Any) -> np.ndarray:
        """Continuous image-pixel coordinates of an instrument-frame point (not rounded)."""
        return (np.asarray(p_nm, dtype=float) - self.pixel_origin_nm) / self.pitch_nm

    def from_pixels(self, px: Any) -> np.ndarray:
        """Instrument-frame point of image-pixel coordinates, nm."""
        return self.pixel_origin_nm + np.asarray(px, dtype=float) * self.pitch_nm


def moved_frame(frame: CreatecFrame, first_line_centre_nm: np.ndarray) -> CreatecFrame:
    """``frame`` with its first line centred on the point (unquantised): the frame a move will give."""
    return replace(
        frame,
        offset_x_dac=-first_line_centre_nm[0] * 10.0 / frame.A_per_dac_x,
        offset_y_dac=-first_line_centre_nm[1] * 10.0 / frame.A_per_dac_y,
    )


def skipped_drag(
    s: np.ndarray, e: np.ndarray, v: float, g: float, px: np.ndarray, sent: np.ndarray, frame_moved=False
) -> Manipulation:
    """The record of a drag not sent because both ends round to the same whole pixel ``px``: empty traces."""
    empty = np.zeros(0)
    return Manipulation(
        start_nm=s,
        end_nm=e,
        bias_mV=v,
        conductance_uA_per_V=g,
        current_A=empty,
        tip_x_nm=empty.copy(),
        tip_y_nm=empty.copy(),
        tip_z_nm=empty.copy(),
        time_s=empty.copy(),
        metadata={
            "backend": "createc",
            "skipped": f"both ends round to pixel {px[0].tolist()}: latmanip not sent (a no-op drag)",
            "pixels": px.tolist(),
            "sent_start_nm": sent,
            "sent_end_nm": sent,
            "frame_moved": frame_moved,
        },
    )



# -- .dat image files ---------------------------------------------------------------------------------------

DAT_HEADER_BYTES = 0x4000
"""Size of the text header of a Createc ``.dat`` file; the data start right after it."""
DAT_MAGIC = "[Paramco32]"


class DatFormatError(ValueError):
    """A ``.dat`` file is truncated, corrupt or of an unsupported kind; the message says which and where."""


@dataclass
class DatImage:
    """A Createc ``.dat`` image: the header (``key -> value`` strings) and the channels as stored.

    ``images`` has shape ``(channels, num_y, num_x)`` (float32, the file's raw values, row 0 = first line).
    Keys of the form ``"Num.X / Num.X"`` can be looked up by either part (:meth:`param`).
    """

    path: Path | None
    header: dict[str, str]
    images: np.ndarray
    aliases: dict[str, str] = field(default_factory=dict, repr=False)

    def param(self, name: str) -> str:
        """The raw header value for ``name`` (a full key or either side of ``a / b``); KeyError if absent."""
        if name in self.header:
            return self.header[name]
        if name in self.aliases:
            return self.header[self.aliases[name]]
        raise KeyError(f"{name!r} is not in the .dat header{'' if self.path is None else f' of {self.path}'}")

    def number(self, name: str) -> float:
        """A header value as a float (``,`` decimal separators accepted)."""
        raw = self.param(name)
        try:
            return float(raw.replace(",", "."))
        except ValueError:
            raise DatFormatError(f"header {name}={raw!r} is not a number") from None

    @property
    def num_x(self) -> int:
        return self.images.shape[2]

    @property
    def num_y(self) -> int:
        return self.images.shape[1]

    @property
    def channels(self) -> int:
        return self.images.shape[0]

    @property
    def length_x_nm(self) -> float:
        """Frame size along x (``Length x[A]``), nm."""
        return self.number("Length x[A]") / 10.0

    @property
    def length_y_nm(self) -> float:
        """Frame size along y (``Length y[A]``), nm."""
        return self.number("Length y[A]") / 10.0


def _parse_header(raw: bytes, where: str) -> tuple[dict[str, str], dict[str, str]]:
    text = raw.decode("cp1252", errors="replace").replace("\x00", "")
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if not lines or lines[0].strip() != DAT_MAGIC:
        raise DatFormatError(
            f"{where}: first header line is {lines[0].strip()[:40]!r}, expected {DAT_MAGIC!r} "
            "(only zlib-compressed float32 .dat files are supported)"
        )
    header: dict[str, str] = {}
    aliases: dict[str, str] = {}
    for line in lines[1:]:
        if "=" not in line:
            continue
        key, value = line.split("=", 1)
        key = key.strip()
        if not key:
            continue
        header[key] = value.strip()
        if " / " in key:
            for part in key.split(" / "):
                aliases.setdefault(part.strip(), key)
    return header, aliases


def read_dat(path: str | Path | None = None, *, data: bytes | None = None) -> DatImage:
    """Read a Createc ``[Paramco32]`` ``.dat`` image (from ``path``, or from the file's bytes in ``data``).

    Layout: a 16 384-byte cp1252 text header of ``key=value`` lines (first line ``[Paramco32]``), then from
    byte 0x4000 a zlib stream of little-endian float32 values: one leading value that is skipped, then
    ``channels × Num.Y × Num.X`` pixels. ``Channels`` comes from the header (if absent: from the data size).

    Raises
    ------
    DatFormatError
        For a file shorter than its header, a wrong first line, a missing or non-integer ``Num.X``/``Num.Y``,
        a truncated or corrupt zlib stream, or fewer values than the header promises.
    """
    if (path is None) == (data is None):
        raise ValueError("read_dat needs exactly one of path or data")
    where = "data" if path is None else str(path)
    blob = Path(path).read_bytes() if data is None else bytes(data)
    if len(blob) < DAT_HEADER_BYTES:
        raise DatFormatError(
            f"{where}: {len(blob)} bytes, shorter than the {DAT_HEADER_BYTES}-byte header (truncated file)"
        )
    header, aliases = _parse_header(blob[:DAT_HEADER_BYTES], where)
    img = DatImage(None if path is None else Path(path), header, np.zeros((0, 0, 0), np.float32), aliases)
    dims = []
    for name in ("Num.X", "Num.Y"):
        try:
            v = img.number(name)
        except KeyError:
            raise DatFormatError(f"{where}: header has no {name}") from None
        if v != int(v) or v < 1:
            raise DatFormatError(f"{where}: header {name}={img.param(name)!r} is not a positive integer")
        dims.append(int(v))
    nx, ny = dims
    d = zlib.decompressobj()
    try:
        raw = d.decompress(blob[DAT_HEADER_BYTES:])
    except zlib.error as exc:
        raise DatFormatError(
            f"{where}: image data from byte {DAT_HEADER_BYTES:#x} are not a valid zlib stream "
            f"({exc}); the file is corrupt"
        ) from None
    if not d.eof:
        raise DatFormatError(
            f"{where}: the zlib stream ends early ({len(blob) - DAT_HEADER_BYTES} compressed bytes, "
            f"{len(raw)} decompressed); the file is truncated"
        )
    if len(raw) % 4:
        raise DatFormatError(
            f"{where}: {len(raw)} decompressed bytes is not a whole number of float32 values"
        )
    values = np.frombuffer(raw, dtype="<f4")
    try:
        channels = int(img.number("Channels"))
    except KeyError:
        channels = (len(values) - 1) // (nx * ny)
    if channels < 1:
        raise DatFormatError(f"{where}: {len(values)} values cannot hold one {ny} × {nx} channel")
    need = channels * ny * nx + 1
    if len(values) < need:
        raise DatFormatError(
            f"{where}: {len(values)} float32 values, but 1 + {channels} channels × {ny} × {nx} = "
            f"{need} are needed; the data are truncated"
        )
    img.images = values[1:need].reshape(channels, ny, nx).copy()
    return img


def write_dat(path: str | Path | None, header: dict[str, Any], images: Any) -> bytes:
    """Write (and return the bytes of) a ``[Paramco32]`` ``.dat`` file: the inverse of :func:`read_dat`.

    ``images`` is ``(channels, ny, nx)``; ``Num.X``, ``Num.Y`` and ``Channels`` are set from it (as
    ``"Num.X / Num.X"`` etc., the way STMAFM writes them). ``path=None`` only returns the bytes.
    """
    arr = np.asarray(images, dtype="<f4")
    if arr.ndim != 3 or 0 in arr.shape:
        raise ValueError(f"images must be a non-empty (channels, ny, nx) array, got shape {arr.shape}")
    ch, ny, nx = arr.shape
    fields = {k: v for k, v in header.items() if k.split(" / ")[0] not in ("Num.X", "Num.Y", "Channels")}
    fields.update({"Num.X / Num.X": nx, "Num.Y / Num.Y": ny, "Channels / Channels": ch})
    text = DAT_MAGIC + "\r\n" + "".join(f"{k}={v}\r\n" for k, v in fields.items())
    head = text.encode("cp1252")
    if len(head) > DAT_HEADER_BYTES:
        raise ValueError(
            f"header text is {len(head)} bytes, more than the {DAT_HEADER_BYTES} a .dat file has"
        )
    payload = np.concatenate([np.zeros(1, "<f4"), arr.ravel()]).tobytes()
    blob = head.ljust(DAT_HEADER_BYTES, b"\x00") + zlib.compress(payload)
    if path is not None:
        Path(path).write_bytes(blob)
    return blob
