"""A multichannel WAV file as the acquisition source (services/acquisition/wav.py).

Unit tests of reading, scaling, resampling and the start-up errors, and one multi-process test:
a WAV file written from the buffers of a synthesised (recorded) run drives the localizer of a
new run to exactly the same fixes.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.io import wavfile

from hil.observe.mcap import read_mcap
from hil.studies.run import execute
from services.acquisition.core import AcousticChannelConfig, BeaconParams, synthesize_buffer
from services.acquisition.service import AcquisitionConfig, AcquisitionService
from services.acquisition.wav import WavError, WavSource, load_wav, pcm_to_float
from services.localizer.core import LocalizerConfig, localize
from shared.config import ConfigError, from_mapping
from shared.protocol import AcqBuffer, decode
from shared.runtime import RuntimeConfig
from tests.conftest import scenario

DEPTH_M = 3.8


def _tone(fs_hz: float, seconds: float, ship_xy: tuple[float, float]) -> np.ndarray:
    """(4, n) hydrophone signals of a static geometry, synthesised at ``fs_hz``, no noise."""
    n = round(fs_hz * seconds)
    cfg = AcousticChannelConfig(fs_hz=fs_hz, n_samples=n, add_noise=False)
    ship = np.array([[0.0, *ship_xy], [seconds + 1.0, *ship_xy]])
    auv = np.array([[0.0, 0.0, 0.0, 0.0], [seconds + 1.0, 0.0, 0.0, 0.0]])
    buf = synthesize_buffer(0.0, ship, auv, DEPTH_M, BeaconParams(), cfg, np.random.default_rng(0))
    return np.asarray(buf.samples, dtype=np.float64)


def test_pcm_scaling() -> None:
    assert pcm_to_float(np.array([-32768, 0, 16384], np.int16)).tolist() == [-1.0, 0.0, 0.5]
    assert pcm_to_float(np.array([0, 128, 192], np.uint8)).tolist() == [-1.0, 0.0, 0.5]
    assert pcm_to_float(np.array([0.25], np.float32)).tolist() == [0.25]


def test_48khz_int16_wav_is_resampled_and_localizes(tmp_path: Path) -> None:
    ship_xy = (3.0, 1.5)  # ship ahead and to starboard of an AUV heading along x
    x48 = _tone(48_000.0, 1.0, ship_xy)
    path = tmp_path / "trial.wav"
    scale = 0.5 / np.abs(x48).max()
    wavfile.write(path, 48_000, np.round(x48.T * scale * 32767).astype(np.int16))
    y = load_wav(path, 4, 10_000.0, gain=1.0 / scale)
    assert y.shape == (4, 10_000) and y.dtype == np.float32
    ref = _tone(10_000.0, 1.0, ship_xy)
    # Away from the edges of the file the resampled signal is the 10 kHz signal.
    assert np.max(np.abs(y[:, 500:-500] - ref[:, 500:-500])) < 0.01 * np.abs(ref).max()
    src = WavSource(y, 10_000.0, 500)
    buf = src.buffer(0.5)
    assert buf is not None and buf.samples.shape == (4, 500) and buf.t0_s == 0.5
    fix = localize(buf.samples, DEPTH_M, LocalizerConfig(), buf.gain)
    assert fix.valid
    np.testing.assert_allclose(fix.e_b_m, ship_xy, atol=0.1)
    assert src.buffer(0.96) is None  # past the end of a 1 s file
    looped = WavSource(y, 10_000.0, 500, loop=True).buffer(0.96)
    assert looped is not None
    np.testing.assert_array_equal(looped.samples[:, 400:], y[:, :100])


def _service(cfg: AcquisitionConfig) -> AcquisitionService:
    return AcquisitionService(cfg, RuntimeConfig(), out=None)  # type: ignore[arg-type]


@pytest.mark.filterwarnings("ignore::scipy.io.wavfile.WavFileWarning")
def test_missing_file_or_wrong_channels_stop_start_up_naming_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.wav"
    with pytest.raises(WavError, match=r"nope\.wav.*does not exist"):
        _service(AcquisitionConfig(source="wav", wav_path=str(missing)))
    stereo = tmp_path / "stereo.wav"
    wavfile.write(stereo, 10_000, np.zeros((1000, 2), np.int16))
    with pytest.raises(WavError, match=r"stereo\.wav.* has 2 channel\(s\); .* needs 4"):
        _service(AcquisitionConfig(source="wav", wav_path=str(stereo)))
    junk = tmp_path / "junk.wav"
    junk.write_bytes(b"RIFF0000WAVEnot really")
    with pytest.raises(WavError, match=r"junk\.wav.*cannot be read"):
        _service(AcquisitionConfig(source="wav", wav_path=str(junk)))
    with pytest.raises(ConfigError, match="wav_path"):
        from_mapping(AcquisitionConfig, {"source": "wav"}, "test")
    with pytest.raises(ConfigError, match="source"):
        from_mapping(AcquisitionConfig, {"source": "mp3"}, "test")


@pytest.mark.multiproc
def test_wav_from_a_synthesised_run_gives_the_same_fixes(tmp_path: Path, no_orphans: None) -> None:
    sc = scenario("nominal", duration_s=3.0)
    ref_file = tmp_path / "synth.mcap"
    execute(sc, tmp_path / "synth", progress=False, record=ref_file)
    ref = read_mcap(ref_file)
    bufs = [decode(m.data, AcqBuffer) for m in ref.by_suffix("acq/buffer")]
    assert len(bufs) == 60 and bufs[0].t0_s == 0.0
    # The four hydrophones of the whole run, one after the other, as a float32 WAV at 10 kHz.
    wav = tmp_path / "run.wav"
    wavfile.write(wav, 10_000, np.ascontiguousarray(np.concatenate([b.samples for b in bufs], 1).T))

    sc_wav = replace(sc, acquisition=replace(sc.acquisition, source="wav", wav_path=str(wav)))
    new_file = tmp_path / "wav.mcap"
    execute(sc_wav, tmp_path / "wav", progress=False, record=new_file)
    new = read_mcap(new_file)
    ref_fixes = [m.data for m in ref.by_suffix("loc/fix")]
    assert len(ref_fixes) == 60
    assert [m.data for m in new.by_suffix("loc/fix")] == ref_fixes
