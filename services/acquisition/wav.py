"""A multichannel WAV file as the acquisition source, instead of the synthesised channel.

A recording of the four hydrophones (a sea trial, a tank test, or a file written from an
emulated run) is read once at start-up with :func:`scipy.io.wavfile.read`, converted to float
(integer PCM scaled to [-1, 1), float PCM as is), multiplied by ``wav_gain``, and resampled to
the DAQ rate with :func:`scipy.signal.resample_poly` when its rate differs. Buffer ``k`` is
samples ``[round(t0 fs), round(t0 fs) + n)`` of every channel, ``t0`` being the window's start
on the run's clock, so the file's first sample is the run's t = 0.

Everything but :func:`load_wav` is pure.
"""

from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from services.acquisition.core import AcquiredBuffer


class WavError(ValueError):
    """The WAV file cannot be used; the message names the file and the reason."""


def pcm_to_float(data: NDArray[np.generic]) -> NDArray[np.float64]:
    """Samples of any WAV sample format as float64 in [-1, 1) (float formats unchanged).

    Parameters
    ----------
    data : ndarray, shape (n_frames, n_channels) or (n_frames,)
        As returned by :func:`scipy.io.wavfile.read`.

    Returns
    -------
    ndarray, same shape, float64
    """
    kind = data.dtype.kind
    if kind == "f":
        return np.asarray(data, dtype=np.float64)
    if kind == "u":  # 8-bit WAV is unsigned with its zero at 128
        half = float(2 ** (8 * data.dtype.itemsize - 1))
        return (np.asarray(data, dtype=np.float64) - half) / half
    if kind == "i":
        return np.asarray(data, dtype=np.float64) / float(2 ** (8 * data.dtype.itemsize - 1))
    raise WavError(f"unsupported WAV sample type {data.dtype}")


def resample(x: NDArray[np.float64], fs_in_hz: float, fs_out_hz: float) -> NDArray[np.float64]:
    """Resample every row of ``x`` from ``fs_in_hz`` to ``fs_out_hz`` (polyphase, scipy).

    Parameters
    ----------
    x : ndarray, shape (n_channels, n_in)
    fs_in_hz, fs_out_hz : float
        Sample rates; their ratio is approximated by a fraction with denominator <= 1000.

    Returns
    -------
    ndarray, shape (n_channels, about n_in * fs_out / fs_in)
        A copy; ``x`` itself when the rates are equal.
    """
    if fs_in_hz == fs_out_hz:
        return x
    from scipy.signal import resample_poly  # 1.5 s to import: only when it is needed

    ratio = Fraction(fs_out_hz / fs_in_hz).limit_denominator(1000)
    return np.asarray(resample_poly(x, ratio.numerator, ratio.denominator, axis=1))


def load_wav(
    path: str | Path, n_channels: int, fs_out_hz: float, gain: float = 1.0
) -> NDArray[np.float32]:
    """Read a WAV file as a (n_channels, n) float32 array at ``fs_out_hz``.

    Raises
    ------
    WavError
        Naming the file: missing, unreadable, wrong channel count, empty, non-finite.
    """
    from scipy.io import wavfile

    p = Path(path)
    if not p.is_file():
        raise WavError(f"WAV file {str(p)!r} does not exist (acquisition.wav_path)")
    try:
        fs_in, data = wavfile.read(p)
    except Exception as exc:  # scipy raises ValueError, OSError, even UnboundLocalError on junk
        raise WavError(f"WAV file {str(p)!r} cannot be read: {type(exc).__name__}: {exc}") from None
    chans = 1 if data.ndim == 1 else int(data.shape[1])
    if chans != n_channels:
        raise WavError(
            f"WAV file {str(p)!r} has {chans} channel(s); the acquisition needs {n_channels} "
            "(one per hydrophone, in channel order)"
        )
    if data.shape[0] == 0:
        raise WavError(f"WAV file {str(p)!r} has no samples")
    x = pcm_to_float(data.reshape(data.shape[0], chans)).T * gain  # (C, N), channel-major
    if not np.isfinite(x).all():
        raise WavError(f"WAV file {str(p)!r} contains non-finite samples")
    y = resample(x, float(fs_in), fs_out_hz)
    out = np.ascontiguousarray(y, dtype=np.float32)
    out.setflags(write=False)
    return out


class WavSource:
    """Cuts DAQ buffers out of a loaded recording (see the module docstring).

    Parameters
    ----------
    samples : ndarray, shape (n_channels, n_total), float32
        The recording at ``fs_hz`` (from :func:`load_wav`). Not copied; never modified.
    fs_hz : float
        Its sample rate (the DAQ's).
    n_samples : int
        Samples per buffer.
    loop : bool
        Start again from the beginning at the end of the file (else buffers stop there).
    """

    def __init__(
        self, samples: NDArray[np.float32], fs_hz: float, n_samples: int, loop: bool = False
    ) -> None:
        self.samples = samples
        self.fs_hz = fs_hz
        self.n_samples = n_samples
        self.loop = loop

    @property
    def duration_s(self) -> float:
        return self.samples.shape[1] / self.fs_hz

    def buffer(self, t0_s: float) -> AcquiredBuffer | None:
        """The window starting at ``t0_s`` (run time, s), or None past the end of the file."""
        n, total = self.n_samples, self.samples.shape[1]
        if not math.isfinite(t0_s):
            return None
        i0 = round(t0_s * self.fs_hz)
        if i0 < 0:
            return None
        if self.loop:
            idx = (i0 + np.arange(n)) % total
            block = self.samples[:, idx]
        else:
            if i0 + n > total:
                return None
            block = self.samples[:, i0 : i0 + n].copy()
        block.setflags(write=False)
        return AcquiredBuffer(samples=block, gain=1.0, clipped=False, t0_s=t0_s, fs_hz=self.fs_hz)


__all__ = ["WavError", "WavSource", "load_wav", "pcm_to_float", "resample"]
