"""The pyserial side of the session: opening a port with errors that say what to do,
and writing a request with the byte pacing the device needs."""

from __future__ import annotations

import errno
import time

import serial

from driver.errors import PortError


def open_port(path: str, rate: int) -> serial.Serial:
    """``path`` opened at ``rate`` bit/s, 8N1, no flow control, 10 ms read timeout.

    Raises :class:`PortError` saying why it cannot be opened (missing, permission,
    busy, not a serial port)."""
    ser = serial.Serial(baudrate=rate, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                        stopbits=serial.STOPBITS_ONE, timeout=0.01, write_timeout=1.0,
                        xonxoff=False, rtscts=False, dsrdtr=False)
    ser.port = path
    try:
        ser.open()
    except serial.SerialException as exc:
        raise _port_error(path, exc) from None
    except (OSError, ValueError) as exc:
        raise PortError(f"cannot open {path}: {exc}") from None
    return ser


def write_paced(ser: serial.Serial, payload: bytes, byte_gap: float) -> None:
    """Write ``payload`` in one write (``byte_gap`` 0) or byte by byte at least
    ``byte_gap`` seconds apart, busy-waiting (sleep() is far coarser than the 55 us
    the device needs at 500 kBd)."""
    if byte_gap <= 0:
        ser.write(payload)
        return
    next_at = time.perf_counter()
    for b in payload:
        while time.perf_counter() < next_at:
            pass
        ser.write(bytes((b,)))
        next_at = time.perf_counter() + byte_gap


def _port_error(port: str, exc: serial.SerialException) -> PortError:
    code = getattr(exc, "errno", None)
    if code == errno.ENOENT:
        return PortError(f"serial port {port} does not exist (check the path; "
                         "USB adapters appear as /dev/ttyUSB* or /dev/ttyACM*)")
    if code in (errno.EACCES, errno.EPERM):
        return PortError(f"permission denied opening {port}: add your user to the 'dialout' group "
                         "(sudo usermod -aG dialout $USER, then log in again)")
    if code == errno.EBUSY or "exclusively lock" in str(exc):
        return PortError(f"serial port {port} is busy (another program has it open)")
    if code == errno.EISDIR:
        return PortError(f"{port} is a directory, not a serial port")
    if "Could not configure port" in str(exc) or code == errno.ENOTTY:
        return PortError(f"{port} is not a serial port")
    return PortError(f"cannot open serial port {port}: {exc}")


__all__ = ["open_port", "write_paced"]
