"""The camera sensor model: linear radiance (W m^-2 sr^-1) in, 8-bit pixels out.

Pipeline per pixel and channel (all in electrons until the ADC):

1. Optics (the camera equation): sensor irradiance ``E = L * pi / (4 N^2) * falloff``, with
   the f-number ``N`` and the vignetting falloff ``cos(theta)^p`` of the off-axis angle
   (``p = 4`` is the natural cos^4 law; 0 disables it).
2. Photo-conversion: ``e = QE * E * A_pix * t_exp / (h c / lambda)`` electrons, with one
   representative wavelength per channel (grey cameras: their mean). ``A_pix`` is the area
   one *rendered* pixel covers on the sensor: the physical sensor (``native_width_px`` pixels of
   ``pixel_pitch_um``) sampled at the rendered width, i.e. the native image averaged down, which
   collects ``n = (native / width)^2`` native pixels: full well ``n * FW`` and read noise
   ``sqrt(n) * sigma_read`` (the ISP sums/averages them digitally).
3. Noise: photon shot noise (Poisson, or its Gaussian limit -- the default, exact in
   distribution to < 1 % above ~30 e- and several times faster), dark current, Gaussian read
   noise, seeded by the caller's generator.
4. Saturation at the full well, analogue ``gain`` (1: full well maps to white), 8-bit
   quantisation after an optional encoding: ``srgb`` (IEC 61966-2-1), ``gamma`` (x^(1/gamma)) or
   ``linear``. The encoding is recorded in the ground truth so a consumer can linearise.

Exposure: ``auto_exposure = "off"`` uses ``exposure_s`` as given; ``"episode"`` (default)
meters once, on the first frame of an episode, and then keeps the exposure fixed, so the
person's tiny NLOS signal is not normalised away frame to frame while scenes of any light level
land mid-range; ``"frame"`` meters every frame like a consumer camera (it partly cancels the
uniform darkening the person causes: use it only to study that). Metering sets the mean
noise-free signal to ``ae_target`` of full scale (linear), then clamps to
``[min_exposure_s, max_exposure_s]``.

Rolling shutter: ``rolling_shutter_row_s > 0`` delays row ``r`` by ``r * row_s``; the rig
renders the frame in bands with the pose source's pose at each band's mid time (this module
only reports the row times). Defaults are D435i-like: colour OV2740 (1.4 um, f/2.0, 1920
wide), stereo OV9282 (3 um, global shutter, 1280 wide, grey).
"""

from __future__ import annotations

import math
from typing import Literal

import numba as nb
import numpy as np
import pydantic
from numpy.typing import NDArray

from perception.camera import PinholeCamera
from perception.config import Options

F32 = NDArray[np.float32]

PLANCK = 6.62607015e-34  # J s
LIGHT_SPEED = 299792458.0  # m/s
#: Size of the linear-to-8-bit lookup table (16 bits: < 0.06 DN error even near black in sRGB).
_LUT_SIZE = 65536


@nb.njit(cache=True, nogil=True)
def _capture_kernel(radiance, falloff, k, dark_e, read_var, full_well, scale, normals, lut,
                    out):  # pragma: no cover - compiled
    """One pass of the Gaussian-noise pipeline (the normals come from the caller's seeded
    numpy generator, so frames stay reproducible): electrons, shot + read noise, well
    saturation, gain, 16-bit linear code, 8-bit lookup."""
    h, w, c = radiance.shape
    top = lut.size - 1
    for r in range(h):
        for col in range(w):
            f = falloff[r, col, 0]
            for ch in range(c):
                e = radiance[r, col, ch] * f * k[ch] + dark_e
                e += math.sqrt(max(e, 0.0) + read_var) * normals[r, col, ch]
                e = min(e, full_well)
                x = min(max(e * scale, 0.0), 1.0)
                out[r, col, ch] = lut[int(x * top + 0.5)]


class SensorModelOptions(Options):
    """One camera's sensor: optics, photo-conversion, noise, exposure and encoding."""

    f_number: float = pydantic.Field(2.0, gt=0.0)
    pixel_pitch_um: float = pydantic.Field(1.4, gt=0.0)
    native_width_px: int = pydantic.Field(1920, gt=0)
    qe: float = pydantic.Field(0.6, gt=0.0, le=1.0)
    #: Representative wavelength of each RGB channel (nm), for the photon energy.
    wavelengths_nm: tuple[float, float, float] = (610.0, 540.0, 465.0)
    full_well_e: float = pydantic.Field(6000.0, gt=0.0)
    read_noise_e: float = pydantic.Field(2.5, ge=0.0)
    dark_current_e_s: float = pydantic.Field(5.0, ge=0.0)
    shot_noise: Literal["gaussian", "poisson", "off"] = "gaussian"
    gain: float = pydantic.Field(1.0, gt=0.0)
    exposure_s: float = pydantic.Field(0.01, gt=0.0)
    auto_exposure: Literal["off", "episode", "frame"] = "episode"
    ae_target: float = pydantic.Field(0.18, gt=0.0, lt=1.0)
    min_exposure_s: float = pydantic.Field(1e-5, gt=0.0)
    max_exposure_s: float = pydantic.Field(0.1, gt=0.0)
    #: Vignetting falloff exponent p of cos(theta)^p (4: natural cos^4 law, 0: none).
    vignetting_exponent: float = pydantic.Field(4.0, ge=0.0)
    #: Rolling-shutter row delay (s); 0 is a global shutter.
    rolling_shutter_row_s: float = pydantic.Field(0.0, ge=0.0)
    #: Bands a rolling-shutter frame is rendered in (one pose per band).
    rolling_shutter_bands: int = pydantic.Field(8, ge=1, le=4096)
    encoding: Literal["srgb", "gamma", "linear"] = "srgb"
    gamma: float = pydantic.Field(2.2, gt=0.0)

    @pydantic.model_validator(mode="after")
    def _exposure_range(self) -> SensorModelOptions:
        if self.max_exposure_s < self.min_exposure_s:
            raise ValueError(f"max_exposure_s ({self.max_exposure_s}) is below min_exposure_s "
                             f"({self.min_exposure_s})")
        return self


def _stereo_defaults() -> SensorModelOptions:
    # OV9282: 3 um global-shutter grey sensor, 1280 wide; larger wells than the colour sensor.
    return SensorModelOptions(pixel_pitch_um=3.0, native_width_px=1280, full_well_e=9000.0,
                              read_noise_e=3.5, qe=0.5)


class SensorOptions(Options):
    """The ``sensor`` section of a scenario: the colour and the stereo cameras' sensors."""

    color: SensorModelOptions = SensorModelOptions()
    stereo: SensorModelOptions = pydantic.Field(default_factory=_stereo_defaults)


def encode(linear: NDArray, encoding: str, gamma: float = 2.2) -> NDArray[np.float64]:
    """Encode linear values in [0, 1] for 8-bit storage (``srgb``, ``gamma`` or ``linear``)."""
    x = np.clip(np.asarray(linear, dtype=float), 0.0, 1.0)
    if encoding == "srgb":
        return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    if encoding == "gamma":
        return x ** (1 / gamma)
    if encoding == "linear":
        return x
    raise ValueError(f"unknown encoding {encoding!r}")


def decode(value: NDArray, encoding: str, gamma: float = 2.2) -> NDArray[np.float64]:
    """Invert :func:`encode`: stored values in [0, 1] back to linear."""
    y = np.clip(np.asarray(value, dtype=float), 0.0, 1.0)
    if encoding == "srgb":
        return np.where(y <= 0.04045, y / 12.92, ((y + 0.055) / 1.055) ** 2.4)
    if encoding == "gamma":
        return y ** gamma
    if encoding == "linear":
        return y
    raise ValueError(f"unknown encoding {encoding!r}")


class SensorModel:
    """One camera's sensor, bound to the rendered image size; holds the current exposure."""

    def __init__(self, options: SensorModelOptions, camera: PinholeCamera,
                 channels: int = 3) -> None:
        if channels not in (1, 3):
            raise ValueError(f"channels must be 1 or 3, got {channels}")
        self.options, self.camera, self.channels = options, camera, channels
        o = options
        self.binning = (o.native_width_px / camera.width) ** 2
        pitch_m = o.pixel_pitch_um * 1e-6 * o.native_width_px / camera.width
        lam = np.array(o.wavelengths_nm) * 1e-9
        if channels == 1:
            lam = np.array([lam.mean()])
        photon_j = PLANCK * LIGHT_SPEED / lam
        #: Electrons per second per unit radiance on the optical axis, per channel.
        self.electrons_per_radiance_s = (o.qe * math.pi / (4 * o.f_number ** 2) * pitch_m ** 2
                                         / photon_j).astype(np.float32)
        self.full_well = float(o.full_well_e * self.binning)
        self.read_sigma = float(o.read_noise_e * math.sqrt(self.binning))
        rays = camera.rays()
        cos_theta = 1.0 / np.linalg.norm(rays, axis=-1)
        self.falloff = (cos_theta ** o.vignetting_exponent).astype(np.float32)[..., None]
        self.exposure_s = float(o.exposure_s)
        self._metered = False
        #: The Gaussian draws of one frame, refilled in place per capture (no allocation).
        self._normals = np.empty((camera.height, camera.width, channels), np.float32)
        # Linear [0, 1] -> stored 8-bit code, through a 16-bit table (encoding is per pixel the
        # costliest step otherwise: a power per value).
        codes = encode(np.linspace(0.0, 1.0, _LUT_SIZE), o.encoding, o.gamma)
        self._lut = np.round(codes * 255.0).astype(np.uint8)

    # -- exposure
    def mean_electrons(self, radiance: NDArray, exposure_s: float | None = None) -> F32:
        """Noise-free signal electrons (H, W, C) of a linear radiance image (H, W, C)."""
        t = self.exposure_s if exposure_s is None else exposure_s
        rad = self._check(radiance)
        return rad * self.falloff * (self.electrons_per_radiance_s * np.float32(t))

    def metered_exposure(self, radiance: NDArray) -> float:
        """The exposure (s) that puts the mean noise-free signal at ``ae_target`` of full scale."""
        o = self.options
        per_s = float(np.mean(self.mean_electrons(radiance, 1.0)))
        if per_s <= 0:
            return o.max_exposure_s
        t = o.ae_target * self.full_well / (o.gain * per_s)
        return float(min(max(t, o.min_exposure_s), o.max_exposure_s))

    def start_episode(self) -> None:
        """Forget a metered exposure: the next frame meters again (``episode`` mode)."""
        self._metered = False
        self.exposure_s = float(self.options.exposure_s)

    @property
    def metered(self) -> bool:
        """Whether this episode's exposure has been metered (``episode`` mode keeps it)."""
        return self._metered

    def adopt_exposure(self, exposure_s: float, metered: bool) -> None:
        """Take another sensor's exposure state: a copy of this one rendering elsewhere (the
        sim source's render process) meters, and this one follows."""
        if not (math.isfinite(exposure_s) and exposure_s > 0):
            raise ValueError(f"exposure_s must be positive and finite, got {exposure_s}")
        self.exposure_s = float(exposure_s)
        self._metered = bool(metered)

    def expose(self, radiance: NDArray) -> float:
        """Apply the auto-exposure mode to this frame's radiance; return the exposure (s)."""
        mode = self.options.auto_exposure
        if mode == "frame" or (mode == "episode" and not self._metered):
            self.exposure_s = self.metered_exposure(radiance)
            self._metered = True
        return self.exposure_s

    # -- capture
    def signal(self, radiance: NDArray) -> F32:
        """Noise-free linear signal in [0, 1] of full scale (before quantisation)."""
        e = self.mean_electrons(radiance) + np.float32(self.options.dark_current_e_s
                                                       * self.exposure_s)
        return np.clip(e * np.float32(self.options.gain / self.full_well), 0.0, 1.0)

    def capture(self, radiance: NDArray, rng: np.random.Generator) -> NDArray[np.uint8]:
        """One noisy 8-bit frame (H, W, C) of linear radiance, at the current exposure."""
        o = self.options
        if o.shot_noise == "gaussian":
            # Shot (variance = mean) and read noise are independent Gaussians: one draw.
            rad = self._check(radiance)
            normals = rng.standard_normal(dtype=np.float32, out=self._normals)
            out = np.empty(rad.shape, dtype=np.uint8)
            _capture_kernel(rad, self.falloff, self.electrons_per_radiance_s * self.exposure_s,
                            o.dark_current_e_s * self.exposure_s, self.read_sigma ** 2,
                            self.full_well, o.gain / self.full_well, normals, self._lut, out)
            return out
        e = self.mean_electrons(radiance) + np.float32(o.dark_current_e_s * self.exposure_s)
        if o.shot_noise == "poisson":
            e = rng.poisson(np.maximum(e, 0.0)).astype(np.float32)
        if self.read_sigma > 0:
            e = e + np.float32(self.read_sigma) * rng.standard_normal(e.shape, dtype=np.float32)
        e = np.minimum(e, np.float32(self.full_well))  # the well saturates before the amplifier
        linear = np.clip(e * np.float32(o.gain / self.full_well), 0.0, 1.0)
        return self._lut[(linear * np.float32(_LUT_SIZE - 1) + np.float32(0.5)).astype(np.int32)]

    def quantise(self, radiance: NDArray) -> NDArray[np.uint8]:
        """The noise-free 8-bit frame (for references and tests)."""
        linear = self.signal(radiance)
        return self._lut[(linear * np.float32(_LUT_SIZE - 1) + np.float32(0.5)).astype(np.int32)]

    def linearise(self, image: NDArray[np.uint8]) -> NDArray[np.float64]:
        """Stored 8-bit codes back to the linear signal in [0, 1]."""
        return decode(np.asarray(image, dtype=float) / 255.0, self.options.encoding,
                      self.options.gamma)

    def row_times(self) -> NDArray[np.float64]:
        """Each row's exposure-centre delay after the frame time (s); zeros: global shutter."""
        return np.arange(self.camera.height) * self.options.rolling_shutter_row_s

    def truth(self) -> dict[str, object]:
        """The sensor state a consumer of the frames needs (for the JSON ground truth)."""
        o = self.options
        return {"exposure_s": self.exposure_s, "gain": o.gain, "encoding": o.encoding,
                "gamma": o.gamma if o.encoding == "gamma" else None,
                "auto_exposure": o.auto_exposure, "full_well_e": self.full_well,
                "read_noise_e": self.read_sigma, "binning": self.binning,
                "electrons_per_radiance_s": [float(x) for x in self.electrons_per_radiance_s],
                "vignetting_exponent": o.vignetting_exponent,
                "rolling_shutter_row_s": o.rolling_shutter_row_s}

    def _check(self, radiance: NDArray) -> F32:
        rad = np.asarray(radiance, dtype=np.float32)
        h, w = self.camera.height, self.camera.width
        if rad.shape != (h, w, self.channels):
            raise ValueError(f"radiance must be ({h}, {w}, {self.channels}), got {rad.shape}")
        return rad
