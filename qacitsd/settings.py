"""The daemon's settings (config/qacitsd.toml) and per-sequence parameters, strictly validated."""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    field_validator,
    model_validator,
)

from instruments.nirc2 import NOMINAL_VORTEX_CENTER_PX
from instruments.wire import is_endpoint, is_local_endpoint
from qacitsd.core.control import (
    CommandMatrix,
    HealthParams,
    OptimizationParams,
    PIParams,
)
from qacitsd.core.lock import IDENTITY
from qacitsd.core.plate import Plate
from qacitsd.runtime.paths import config_dir, expand_runtime, resolve
from qacitsd.runtime.validation import format_validation_error, problems


def _plain_int(value: Any) -> Any:
    # Literal choices validate leniently (512.0 would pass as 512): an integer, or nothing
    if type(value) is not int:
        raise ValueError(f"must be an integer, got {value!r}")
    return value


# Strict scalars: a boolean is not a number and a string is not either (wire and TOML alike);
# a number is finite (NaN would pass every range check by failing every comparison).
Float = Annotated[StrictFloat, Field(allow_inf_nan=False)]
Int = StrictInt
Pair = tuple[Float, Float]
Subarray = Annotated[Literal[128, 256, 512, 1024], BeforeValidator(_plain_int)]
Sampmode = Annotated[Literal[2, 3, 4], BeforeValidator(_plain_int)]


class SettingsError(ValueError):
    """Settings or parameters that fail validation; the message names every key and range."""

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        super().__init__(message)
        self.problems = problems or [message]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _endpoint(value: str) -> str:
    if not is_endpoint(value):
        raise ValueError("must start with tcp://, ipc:// or inproc://")
    return value


# --------------------------------------------------------------------------------------------
# Per-sequence parameters (defaults in [sequence]; any key overridden per start)


class CalibrationParams(_Strict):
    """The calibration step: skies, glow fit, off-axis PSF, the first offset (paper Sect. 2.2)."""

    psf_itime_s: Float = Field(0.02, gt=0.0, le=60.0)
    psf_coadds: Int = Field(100, ge=1, le=10_000)
    psf_subarray: Subarray = 256
    sampmode: Sampmode = 2
    # The off-axis PSF position relative to the vortex, and the nod that takes the star away
    # for the sky frames; both in detector px (PHYSICS.md).
    psf_offset_px: Pair = (35.0, -35.0)
    sky_offset_px: Pair = (600.0, 600.0)
    glow_window_px: Float = Field(60.0, ge=10.0, le=200.0)
    glow_min_snr: Float = Field(10.0, gt=0.0, le=1e6)
    # A glow fit worse than this is refused: 0.2 px of centre error is ≈ 1 mas of pointing.
    glow_max_sigma_px: Float = Field(0.2, gt=0.0, le=10.0)
    psf_search_px: Float = Field(40.0, ge=5.0, le=200.0)
    psf_min_snr: Float = Field(20.0, gt=0.0, le=1e6)
    # What a star's off-axis core can look like: a fit outside these is refused (a hot-pixel
    # cluster, a cosmic ray, a defocused or saturated PSF).  The off-axis PSF through the
    # Lyot stop has a FWHM of ≈ 1 λ/D_L.
    psf_fwhm_lod: tuple[Float, Float] = (0.5, 2.0)
    # How far the fitted PSF may sit from where the nod should have put it (the pointing
    # after acquisition is within 1 λ/D_L; a misrotated mapping adds a few px).
    psf_max_miss_lod: Float = Field(3.0, gt=0.0, le=10.0)
    # The star's expected F_psf (DN/s, as calibration.json reports it: from the star's L′
    # magnitude and the instrument's zero point, or an earlier night's calibration);
    # 0 = not checked.  A measured F_psf more than psf_flux_factor away from it is refused.
    expected_psf_flux_dn_per_s: Float = Field(0.0, ge=0.0, le=1e15)
    psf_flux_factor: Float = Field(3.0, gt=1.0, le=1000.0)

    @field_validator("psf_fwhm_lod")
    @classmethod
    def _fwhm_range(cls, value: tuple[float, float]) -> tuple[float, float]:
        lo, hi = value
        if not 0.0 < lo < hi <= 20.0:
            raise ValueError(f"must be [low, high] λ/D_L with 0 < low < high ≤ 20, got "
                             f"{list(value)}")
        return value


class OptimizationSettings(_Strict):
    """Fast QACITS iterations until converged (|T| < threshold for n_converged frames)."""

    itime_s: Float = Field(0.2, gt=0.0, le=60.0)
    coadds: Int = Field(10, ge=1, le=10_000)
    subarray: Subarray = 512
    sampmode: Sampmode = 2
    gain: Float = Field(0.7, gt=0.0, le=2.0)
    threshold_lod: Float = Field(0.1, gt=0.0, le=1.0)
    n_converged: Int = Field(2, ge=1, le=100)
    max_iterations: Int = Field(10, ge=1, le=1000)
    max_step_lod: Float = Field(1.0, gt=0.0, le=5.0)

    def law(self) -> OptimizationParams:
        """The pure optimisation law's parameters."""
        return OptimizationParams(gain=self.gain, threshold_lod=self.threshold_lod,
                                  n_converged=self.n_converged,
                                  max_iterations=self.max_iterations,
                                  max_step_lod=self.max_step_lod)


class ScienceSettings(_Strict):
    """Science frames, each followed by a proportional-integral correction."""

    itime_s: Float = Field(0.5, gt=0.0, le=600.0)
    coadds: Int = Field(50, ge=1, le=10_000)
    subarray: Subarray = 1024
    sampmode: Sampmode = 2
    frames: Int = Field(30, ge=0, le=1_000_000)   # 0: until stopped
    gain_p: Float = Field(0.3, ge=0.0, le=2.0)
    gain_i: Float = Field(0.1, ge=0.0, le=2.0)
    deadband_lod: Float = Field(0.01, ge=0.0, le=1.0)
    max_step_lod: Float = Field(0.07, gt=0.0, le=5.0)
    integral_limit_lod: Float = Field(0.5, gt=0.0, le=5.0)
    set_point_lod: Pair = (0.0, 0.0)
    # F_psf measured again every this many minutes of sky time during science (the nod to
    # the off-axis PSF position, one PSF frame, the nod back); 0 = never.  Transparency
    # (cirrus) scales every estimate through F_psf.
    psf_refresh_min: Float = Field(0.0, ge=0.0, le=1440.0)

    def law(self) -> PIParams:
        """The pure PI law's parameters."""
        return PIParams(gain_p=self.gain_p, gain_i=self.gain_i, deadband_lod=self.deadband_lod,
                        max_step_lod=self.max_step_lod,
                        integral_limit_lod=self.integral_limit_lod,
                        set_point_lod=self.set_point_lod)


class MatrixSettings(_Strict):
    """The command-matrix measurement: ±step offsets along x and y from the centre."""

    step_lod: Float = Field(0.3, gt=0.0, le=0.5)   # inside the outer model's linear range
    frames_per_point: Int = Field(6, ge=1, le=100)
    # the frames the points are measured with: science frames (0.5 s coadds) saturate a core
    # 0.3 λ/D_L off the vortex, optimisation frames (0.2 s) do not
    frames: Literal["science", "optimization"] = "optimization"
    # before the star goes onto the vortex, nods of the off-axis PSF measure the mapping's
    # geometry, so that even a badly misrotated mapping lands the star in the linear range
    psf_nod_px: Float = Field(30.0, gt=0.0, le=40.0)
    # which matrix the loop uses: the mapping's geometry from the PSF nods (≈ 0.4° and 0.1 %
    # on `misrotated`), or the response of the outer estimates at the centre (it folds in the
    # estimator's own slope and cross-coupling errors, and its noise: ≈ 1°, a few per cent)
    use: Literal["geometry", "response"] = "geometry"


class SequenceParams(_Strict):
    """Everything one sequence runs with; `start key=value` overrides any of it."""

    estimator: Literal["outer", "combined"] = "outer"
    controller: Literal["paper"] = "paper"
    bias_correction: Literal["off"] = "off"
    reuse_calibration: StrictBool = False
    max_invalid: Int = Field(3, ge=1, le=1000)
    divergence_frames: Int = Field(3, ge=1, le=1000)
    divergence_min_lod: Float = Field(0.2, gt=0.0, le=10.0)
    # Star presence: the flux in the two regions over F_psf must reach this (a star near the
    # vortex leaves a few per cent there; an empty sky leaves noise of order 1e-5).
    min_region_flux: Float = Field(0.002, ge=0.0, le=1.0)
    calibration: CalibrationParams = CalibrationParams()
    optimization: OptimizationSettings = OptimizationSettings()
    science: ScienceSettings = ScienceSettings()
    matrix: MatrixSettings = MatrixSettings()

    def health(self) -> HealthParams:
        """The pure health monitor's parameters."""
        return HealthParams(max_invalid=self.max_invalid,
                            divergence_frames=self.divergence_frames,
                            divergence_min_lod=self.divergence_min_lod)


# --------------------------------------------------------------------------------------------
# The daemon's own settings


# The default endpoints: ipc sockets in this user's private runtime directory (0700), so that
# without CURVE no other user of the machine can connect at all (docs/security.md).
DEFAULT_COMMAND_ENDPOINT = "ipc://{runtime_dir}/qacitsd-commands"
DEFAULT_TELEMETRY_ENDPOINT = "ipc://{runtime_dir}/qacitsd-telemetry"


class DaemonSection(_Strict):
    """Where the daemon listens and writes."""

    # {runtime_dir} is this user's runtime directory ($XDG_RUNTIME_DIR/qacits, else
    # /tmp/qacits-<uid>): the daemon and `qacits` expand it alike
    command_endpoint: StrictStr = Field(DEFAULT_COMMAND_ENDPOINT, validate_default=True)
    telemetry_endpoint: StrictStr = Field(DEFAULT_TELEMETRY_ENDPOINT, validate_default=True)
    data_root: StrictStr = "data"           # relative to the working directory
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    heartbeat_s: Float = Field(1.0, gt=0.0, le=60.0)
    instrument: StrictStr = "NIRC2"         # FITS INSTRUME when the camera does not say
    lock_lease_s: Float = Field(600.0, gt=0.0, le=86_400.0)   # control lease between commands
    # Instrument health: both instruments are pinged every health_interval_s, idle or not; a
    # ping unanswered within health_timeout_s makes the instrument "down".  During a sequence
    # an instrument that has not answered for instrument_margin_s is lost (a fault), and an
    # exposure later than its expected duration by more than that is reported overdue.
    health_interval_s: Float = Field(2.0, gt=0.0, le=600.0)
    health_timeout_s: Float = Field(3.0, gt=0.0, le=600.0)
    instrument_margin_s: Float = Field(10.0, gt=0.0, le=3600.0)
    # SIGTERM: how long the running sequence may take to wind down (the exposure aborted,
    # the frame being written finished, the star brought back); below systemd's
    # TimeoutStopSec (60 s in systemd/qacitsd.service).
    shutdown_s: Float = Field(30.0, gt=0.0, le=3600.0)

    @field_validator("command_endpoint", "telemetry_endpoint")
    @classmethod
    def _zmq_scheme(cls, value: str) -> str:
        return _endpoint(expand_runtime(value))


class InstrumentSection(_Strict):
    """One instrument driver: the ZeroMQ bridge (simulator or real), or an in-process mock."""

    driver: Literal["zmq", "mock"] = "zmq"
    endpoint: StrictStr = "tcp://127.0.0.1:5580"
    timeout_s: Float = Field(30.0, gt=0.0, le=3600.0)
    retries: Int = Field(2, ge=0, le=100)
    # the instrument server's public key: when set, the driver connects as a CURVE client
    # with the daemon's key pair ([auth] secret_key_file)
    server_public_key_file: StrictStr = ""

    @field_validator("endpoint")
    @classmethod
    def _zmq_scheme(cls, value: str) -> str:
        return _endpoint(value)


class AuthSection(_Strict):
    """CurveZMQ on the command and telemetry sockets (and towards CURVE instruments)."""

    curve: StrictBool = False
    # the daemon's key pair (zmq.auth's .key_secret file); $VARIABLES are expanded, e.g.
    # ${CREDENTIALS_DIRECTORY}/curve-secret under systemd's LoadCredential
    secret_key_file: StrictStr = ""
    # the public keys (*.key files) of the clients allowed to connect
    allowed_clients_dir: StrictStr = ""
    # the daemon's public key, for its clients (`qacits` reads the same config file)
    public_key_file: StrictStr = ""
    # who may `unlock --force` (it hands them the lock): CURVE key names with CURVE on;
    # without it, the `observer@host` names clients claim (no proof: docs/security.md)
    operators: tuple[StrictStr, ...] = Field((), max_length=64)

    @field_validator("operators")
    @classmethod
    def _identities(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for name in value:
            if IDENTITY.fullmatch(name) is None:
                raise ValueError(f"{name[:64]!r} is not an identity (letters, digits and "
                                 ". _ @ -, at most 128)")
        return value

    @model_validator(mode="after")
    def _complete_when_on(self) -> AuthSection:
        if self.curve and not (self.secret_key_file and self.allowed_clients_dir):
            raise ValueError("curve = true needs secret_key_file and allowed_clients_dir")
        return self


class PlateSection(_Strict):
    """λ, D_L, pixel scale (the one λ/D_L), and where to look for the vortex glow."""

    wavelength_m: Float = Field(3.776e-6, ge=1e-7, le=2e-5)
    lyot_diameter_m: Float = Field(8.744, ge=0.1, le=50.0)
    pixel_scale_mas: Float = Field(9.971, ge=0.1, le=1000.0)
    nominal_vortex_center_px: Pair = NOMINAL_VORTEX_CENTER_PX

    def plate(self) -> Plate:
        """The plate these numbers make."""
        return Plate(self.wavelength_m, self.lyot_diameter_m, self.pixel_scale_mas)


class ModelSection(_Strict):
    """The QACITS model file (relative to this config file's directory)."""

    path: StrictStr = "models/keck-nirc2-lp.toml"


class SafetySection(_Strict):
    """Limits that protect the telescope, whatever the controller asks for."""

    max_offset_px: Float = Field(64.0, gt=0.0, le=1024.0)      # one estimate-driven move
    max_loop_sum_lod: Float = Field(2.0, gt=0.0, le=100.0)     # Σ loop corrections, net …
    loop_sum_window_s: Float = Field(1800.0, ge=0.0, le=86_400.0)   # … over this (0: since opt.)
    max_nod_px: Float = Field(1000.0, gt=0.0, le=10_000.0)     # configured sky nods
    # the net of the manual offsets (`qacits offset`) since the last sequence began, per axis
    max_manual_sum_px: Float = Field(128.0, gt=0.0, le=10_000.0)


class Settings(_Strict):
    """Everything in config/qacitsd.toml."""

    daemon: DaemonSection = DaemonSection()
    camera: InstrumentSection = InstrumentSection()
    telescope: InstrumentSection = InstrumentSection(endpoint="tcp://127.0.0.1:5581")
    plate: PlateSection = PlateSection()
    model: ModelSection = ModelSection()
    safety: SafetySection = SafetySection()
    auth: AuthSection = AuthSection()
    sequence: SequenceParams = SequenceParams()
    source: str = Field("", exclude=True)

    @model_validator(mode="after")
    def _nods_within_safety(self) -> Settings:
        check_nods(self.sequence, self.safety)
        return self

    @model_validator(mode="after")
    def _open_only_with_curve(self) -> Settings:
        # without CURVE anyone who can connect controls the telescope and the daemon's memory:
        # only this machine (loopback, an ipc path), never the network
        if not self.auth.curve:
            for key in ("command_endpoint", "telemetry_endpoint"):
                endpoint = getattr(self.daemon, key)
                if not is_local_endpoint(endpoint):
                    raise ValueError(
                        f"daemon.{key} {endpoint!r} can be reached from other machines (or, "
                        "an abstract ipc://@ socket, by every local user), and [auth] curve "
                        "is off: turn CURVE on (systemd/qacitsd.toml) or bind to 127.0.0.1 "
                        "or an ipc:// path")
        return self

    @property
    def base_dir(self) -> Path:
        """The directory relative paths of this file are read from."""
        return Path(self.source).parent if self.source else config_dir()

    @property
    def model_path(self) -> Path:
        """The model file, resolved."""
        return resolve(self.model.path, self.base_dir)

    def command_matrix(self) -> CommandMatrix:
        """The default command matrix: identity × λ/D_L in px (calibrate_matrix measures it)."""
        return CommandMatrix.identity(self.plate.plate().lod_px)


def check_nods(params: SequenceParams, safety: SafetySection) -> None:
    """Refuse configured moves beyond the safety limits (ValueError names the key)."""
    cal = params.calibration
    for key, (dx, dy) in (("sequence.calibration.sky_offset_px", cal.sky_offset_px),
                          ("sequence.calibration.psf_offset_px", cal.psf_offset_px)):
        if max(abs(dx), abs(dy)) > safety.max_nod_px:
            raise ValueError(f"{key} ({dx:g}, {dy:g}) exceeds safety.max_nod_px "
                             f"{safety.max_nod_px:g}")
    if max(abs(v) for v in cal.psf_offset_px) > safety.max_offset_px:
        # the move back from the PSF onto the vortex is estimate-driven: it must fit the limit
        raise ValueError(f"sequence.calibration.psf_offset_px {cal.psf_offset_px} exceeds "
                         f"safety.max_offset_px {safety.max_offset_px:g}")


def load_settings(path: str | Path | None = None) -> Settings:
    """Read and validate qacitsd.toml (default: the config directory's); errors name the keys."""
    p = Path(path) if path is not None else config_dir() / "qacitsd.toml"
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SettingsError(f"{p}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SettingsError(f"{p}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"{p}: not valid TOML: {exc}") from None
    try:
        settings = Settings.model_validate(data)
    except ValidationError as exc:
        raise SettingsError(format_validation_error(p, exc, Settings),
                            problems(exc, Settings)) from None
    return settings.model_copy(update={"source": str(p)})


# --------------------------------------------------------------------------------------------
# Overrides: dotted keys from the command line or the wire


def flatten(params: BaseModel) -> dict[str, Any]:
    """{dotted key: value} of every parameter (JSON-ready; tuples become lists)."""
    out: dict[str, Any] = {}

    def walk(prefix: str, obj: Any) -> None:
        if isinstance(obj, BaseModel):
            for name in type(obj).model_fields:
                walk(f"{prefix}{name}." if isinstance(getattr(obj, name), BaseModel)
                     else f"{prefix}{name}", getattr(obj, name))
        else:
            out[prefix] = list(obj) if isinstance(obj, tuple) else obj

    walk("", params)
    return out


MAX_OVERRIDES = 64


def with_overrides(params: SequenceParams, overrides: Mapping[str, Any],
                   safety: SafetySection | None = None) -> SequenceParams:
    """A copy of `params` with dotted-key overrides, validated; SettingsError names each key."""
    if not isinstance(overrides, Mapping):
        raise SettingsError(f"parameters must be a mapping of dotted keys, got "
                            f"{type(overrides).__name__}")
    if len(overrides) > MAX_OVERRIDES:
        raise SettingsError(f"too many parameters ({len(overrides)}; at most {MAX_OVERRIDES})")
    doc: dict[str, Any] = params.model_dump()
    known = flatten(params)
    for key, value in overrides.items():
        if not isinstance(key, str) or key not in known:
            near = sorted(k for k in known if isinstance(key, str) and k.split(".")[-1]
                          == key.split(".")[-1])
            hint = f"; did you mean {', '.join(near)}?" if near else ""
            raise SettingsError(f"{key!r}: unknown parameter{hint} (`qacits show` lists them)")
        node = doc
        *parents, leaf = key.split(".")
        for part in parents:
            node = node[part]
        node[leaf] = value
    try:
        new = SequenceParams.model_validate(doc)
    except ValidationError as exc:
        lines = problems(exc, SequenceParams)
        raise SettingsError("; ".join(lines), lines) from None
    if safety is not None:
        try:
            check_nods(new, safety)
        except ValueError as exc:
            raise SettingsError(str(exc)) from None
    return new

