"""Simulator configuration (``lapnav sim`` and tests of every stage that need exact ground truth)."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import InputError

MOTIONS = ("zoom_in", "zoom_out", "follow", "random", "loop", "still")
PHOTOMETRIC_MODES = ("per_frame", "fixed")


@dataclass
class SimConfig:
    """One simulated stereo sequence. The scene depends only on ``seed``; the trajectory on
    (``motion``, ``seed``, ``frames``); all trajectories of a seed look at the same tissue, in one world frame."""

    width: int = 640  # px: image width
    height: int = 512  # px: image height
    frames: int = 150  # number of stereo frames
    motion: str = "follow"  # zoom_in | zoom_out | follow | random | loop | still
    seed: int = 0  # scene seed (and, with motion, the trajectory and noise seed)
    fps: float = 15.0  # Hz: frame rate (stamps are start_time + i / fps)
    baseline: float = 0.0043  # m: stereo baseline (SCARED-like 4.2-4.4 mm)
    focal_1280: float = 1070.0  # px: focal length at 1280x1024, scaled by width / 1280
    noise_sigma: float = 1.0  # grey levels: std of the Gaussian sensor noise (0 = none)
    gain_range: tuple = (1.0, 1.0)  # image gain interval (e.g. 0.7 1.3 for localization queries)
    gamma_range: tuple = (1.0, 1.0)  # gamma interval applied to the [0,1] image (e.g. 0.8 1.2)
    blur_sigma_max: float = 0.0  # px: Gaussian blur sigma drawn in [0, blur_sigma_max] (<= 1.2 advised)
    photometric: str = "per_frame"  # per_frame: gain/gamma/blur drawn for every frame; fixed: once per sequence
    specular: float = 1.0  # strength of the wet-tissue specular highlights (0 = matte)
    vignetting: float = 0.15  # fractional brightness loss at the image corners (0 = none)
    light_falloff: bool = True  # inverse-square light fall-off with an auto-exposure on the median depth
    start_time: float = 1.0  # s: stamp of frame 0
    max_step_m: float = 0.0012  # m: largest camera translation between two frames (tracking at fps)
    max_step_deg: float = 1.2  # deg: largest camera rotation between two frames
    gt_spacing: float = 0.0005  # m: spacing of the ground-truth cloud samples on the surface
    glitches: tuple = ()  # perturbations "KIND:START:LENGTH[:VALUE]" (lapnav.sim.glitch): blackout,
    # blur, reinsert, foreign
    scene_from: str = ""  # keyframe folder (stereo pair + GT disparity): fly over its real texture and
    # surface instead of the procedural tissue (lapnav.sim.keyframe); "" = procedural
    scene_scale: float = 1.2  # keyframe scenes: the keyframe's disparity is read with baseline * this
    instruments: int = 0  # laparoscopic instruments in the view, 0..3 (lapnav.sim.instruments)
    instrument_coverage: float = 0.0  # share of the view the instruments aim to cover together, varied
    # +-25 % over time, within [0.02, 0.45]; 0 = 0.05 + 0.025 * instruments (N = 2: 10 %)
    instrument_nearest: float = 0.35  # least depth of an instrument tip, as a share of the camera's distance to
    # the tissue, within [0.1, 0.6]: 0.2 lets coverage 0.3 reach ~30 % (the tips 8-12 mm from the lens)
    instrument_seed: int = 0  # with seed: the instruments' ports, sizes and motion
    instrument_speed: float = 0.025  # m/s: the speed an instrument tip (its jaw hinge) aims at at most (the lifts
    # that keep it out of the tissue and off the other instruments can add a little)
    breathing_amplitude: float = 0.0  # m: largest non-rigid displacement of the seen tissue by breathing (the
    # field spans +-this between regions of the view; its mean translation removed; lapnav.sim.deformation)
    breathing_hz: float = 0.25  # Hz: breathing rate (ventilators: 0.2-0.25)
    breathing_spatial: float = 0.04  # m: spatial scale (wavelength) of the breathing field's variation
    heartbeat: float = 0.0  # m: largest displacement by the heartbeat (a 15 mm-sigma region of the view)
    heartbeat_hz: float = 1.2  # Hz
    pushes: int = 0  # instrument pushes: local indentations of 2-10 mm over 10-20 mm, spread over the flight
    deformation_seed: int = 0  # with seed: the field's pattern, phases and pushes

    def __post_init__(self):
        self.gain_range = tuple(float(x) for x in self.gain_range)
        self.gamma_range = tuple(float(x) for x in self.gamma_range)
        from .glitch import parse_glitches

        self.glitches = parse_glitches(self.glitches)
        self.validate()

    def validate(self) -> None:
        if not (16 <= int(self.width) <= 4096 and 16 <= int(self.height) <= 4096):
            raise InputError(f"sim: image size must be within 16..4096 px, got {self.width}x{self.height}")
        if int(self.frames) < 1:
            raise InputError(f"sim: frames must be >= 1, got {self.frames}")
        if self.motion not in MOTIONS:
            raise InputError(f"sim: unknown motion {self.motion!r} (one of {', '.join(MOTIONS)})")
        if self.photometric not in PHOTOMETRIC_MODES:
            raise InputError(f"sim: photometric must be one of {', '.join(PHOTOMETRIC_MODES)}")
        if not self.fps > 0 or not self.baseline > 0 or not self.focal_1280 > 0:
            raise InputError("sim: fps, baseline and focal_1280 must be positive")
        for name, rng, lo, hi in (
            ("gain_range", self.gain_range, 0.05, 5.0),
            ("gamma_range", self.gamma_range, 0.1, 5.0),
        ):
            if len(rng) != 2 or not (lo <= rng[0] <= rng[1] <= hi):
                raise InputError(f"sim: {name} must be two values a <= b within [{lo}, {hi}], got {rng}")
        if not 0 <= self.blur_sigma_max <= 10:
            raise InputError(f"sim: blur_sigma_max must be within [0, 10] px, got {self.blur_sigma_max}")
        if not 0 <= self.noise_sigma <= 50:
            raise InputError(f"sim: noise_sigma must be within [0, 50] grey levels, got {self.noise_sigma}")
        if not 0 <= self.vignetting < 1 or self.specular < 0:
            raise InputError("sim: vignetting must be in [0, 1) and specular >= 0")
        if not 0.1 <= self.scene_scale <= 10:
            raise InputError(f"sim: scene_scale must be within [0.1, 10], got {self.scene_scale}")
        if not (self.max_step_m > 0 and self.max_step_deg > 0 and self.gt_spacing > 0):
            raise InputError("sim: max_step_m, max_step_deg and gt_spacing must be positive")
        if not 0 <= int(self.instruments) <= 3:
            raise InputError(f"sim: instruments must be within 0..3, got {self.instruments}")
        if self.instrument_coverage != 0 and not 0.02 <= self.instrument_coverage <= 0.45:
            raise InputError(
                f"sim: instrument_coverage must be 0 (automatic) or within [0.02, 0.45], got {self.instrument_coverage}"
            )
        if not 0.1 <= self.instrument_nearest <= 0.6:
            raise InputError(f"sim: instrument_nearest must be within [0.1, 0.6], got {self.instrument_nearest}")
        if not 0 < self.instrument_speed <= 0.1:
            raise InputError(f"sim: instrument_speed must be within (0, 0.1] m/s, got {self.instrument_speed}")
        if not (0 <= self.breathing_amplitude <= 0.02 and 0 <= self.heartbeat <= 0.005):
            raise InputError(
                "sim: breathing_amplitude must be within [0, 20] mm and heartbeat within [0, 5] mm, got "
                f"{self.breathing_amplitude * 1e3:g} and {self.heartbeat * 1e3:g} mm"
            )
        if not (0 < self.breathing_hz <= 2 and 0 < self.heartbeat_hz <= 5):
            raise InputError("sim: breathing_hz must be within (0, 2] Hz and heartbeat_hz within (0, 5] Hz")
        if not 0.005 <= self.breathing_spatial <= 1:
            raise InputError(
                f"sim: breathing_spatial must be within [5, 1000] mm, got {self.breathing_spatial * 1e3:g}"
            )
        if not 0 <= int(self.pushes) <= 20:
            raise InputError(f"sim: pushes must be within 0..20, got {self.pushes}")
        for g in self.glitches:
            if g.start >= int(self.frames):
                raise InputError(f"sim: glitch {g} starts after the last frame ({int(self.frames) - 1})")

    @property
    def focal(self) -> float:
        """Focal length (px) at this image width."""
        return self.focal_1280 * self.width / 1280.0
