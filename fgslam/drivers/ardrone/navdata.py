"""AR.Drone 2.0 navdata: decoder and encoder of the UDP 5554 datagram, and conversion to SI/FLU measurements.

Layout (little-endian; ``NAVDATA_FORMAT.md`` in ``datasets/ardrone_navdata_packets``): a 16-byte header
(magic ``0x55667788``, drone-state bit-field, sequence number, vision flag), then options ``uint16 tag,
uint16 size`` (size includes those 4 bytes) packed back to back, ending with the checksum option (tag 0xFFFF,
size 8) whose ``uint32`` is the arithmetic sum of every byte before it.

Every option of firmware 2.x is decoded by tag (:data:`OPTION_LAYOUTS`); bytes past an option's known fields
are kept as ``_extra`` (hex) so that ``encode_navdata(decode_navdata(b)) == b``. Unknown tags are kept raw.

Frames and units. The drone reports in its own body frame, x forward, y right, z down (FRD), with angles
``phi`` (roll), ``theta`` (pitch, nose up positive), ``psi`` (yaw, clockwise seen from above) in millidegrees,
velocities in mm/s and altitude in mm (up positive). :func:`packet_measurements` converts them to fgslam's FLU
body frame exactly as ardrone_autonomy does for its ``/ardrone/navdata`` and ``/ardrone/imu``:
``vx_flu = vx``, ``vy_flu = -vy``, ``vz_flu = -vz``, ``roll = phi``, ``pitch = -theta``, ``yaw = -psi``;
phys-measures gyro (deg/s) ``(x, -y, -z)``, accelerometer (mg) ``(x, -y, -z)`` times g/1000 so that a drone at
rest reads about +9.8 m/s^2 on z (the real packet: ``phys_accs[2] = -942.5 mg``, landed and slightly tilted).
"""

from __future__ import annotations

import collections
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, NamedTuple

from fgslam.errors import (
    NavdataChecksumError,
    NavdataHeaderError,
    NavdataOptionError,
    NavdataTruncatedError,
)
from fgslam.types import Attitude, Imu, Measurement, Navdata, Sensor, SonarAltitude

NAVDATA_MAGIC = 0x55667788
NAVDATA_MAGICS = (0x55667788, 0x55667789)
HEADER_SIZE = 16
OPTION_HEADER_SIZE = 4
CHECKSUM_TAG = 0xFFFF
CHECKSUM_SIZE = 8
MAX_DATAGRAM_SIZE = 4096
GRAVITY_MPS2 = 9.80665
MM_TO_M = 1e-3
MDEG_TO_RAD = math.pi / 180_000.0

# Drone-state bits (SDK ``ardrone_state_mask_t``), bit index -> name.
STATE_BITS: tuple[str, ...] = (
    "flying", "video_enabled", "vision_enabled", "control_algo_angular_speed", "altitude_control_active",
    "user_feedback_start", "command_ack", "camera_ready", "travelling_enabled", "usb_ready", "navdata_demo",
    "navdata_bootstrap", "motors_problem", "communication_lost", "software_fault", "low_battery",
    "user_emergency_landing", "timer_elapsed", "magneto_needs_calibration", "angles_out_of_range", "too_much_wind",
    "ultrasound_deaf", "cutout_detected", "pic_version_ok", "atcodec_thread_on", "navdata_thread_on",
    "video_thread_on", "acquisition_thread_on", "ctrl_watchdog_delay", "adc_watchdog_delay",
    "com_watchdog_problem", "emergency",
)
STATE_FLYING = 1 << 0
STATE_VIDEO_ENABLED = 1 << 1
STATE_COMMAND_ACK = 1 << 6
STATE_CAMERA_READY = 1 << 7
STATE_NAVDATA_DEMO = 1 << 10
STATE_NAVDATA_BOOTSTRAP = 1 << 11
STATE_LOW_BATTERY = 1 << 15
STATE_THREADS_ON = (1 << 24) | (1 << 25) | (1 << 26) | (1 << 27)
STATE_COM_WATCHDOG = 1 << 30
STATE_EMERGENCY = 1 << 31

# Major control states of the demo option.
CONTROL_STATES: tuple[str, ...] = (
    "CTRL_DEFAULT", "CTRL_INIT", "CTRL_LANDED", "CTRL_FLYING", "CTRL_HOVERING", "CTRL_TEST", "CTRL_TRANS_TAKEOFF",
    "CTRL_TRANS_GOTOFIX", "CTRL_TRANS_LANDING", "CTRL_TRANS_LOOPING",
)
CTRL_LANDED = 2
CTRL_FLYING = 3
CTRL_HOVERING = 4
CTRL_TAKEOFF = 6
CTRL_LANDING = 8


class OptionLayout(NamedTuple):
    """One navdata option: its name, fields ``(name, struct code, count)`` and its size on firmware 2.4.8."""

    name: str
    fields: tuple[tuple[str, str, int], ...]
    size: int

    @property
    def struct(self) -> struct.Struct:
        return struct.Struct("<" + "".join(f"{n}{c}" if n > 1 else c for _, c, n in self.fields))

    @property
    def payload_size(self) -> int:
        return self.struct.size


def _f(name: str, code: str, count: int = 1) -> tuple[str, str, int]:
    return (name, code, count)


_M33 = 9
OPTION_LAYOUTS: Mapping[int, OptionLayout] = MappingProxyType({
    0: OptionLayout("demo", (
        _f("fly_state", "H"), _f("ctrl_state", "H"), _f("vbat_flying_percentage", "I"),
        _f("theta", "f"), _f("phi", "f"), _f("psi", "f"), _f("altitude", "i"), _f("vx", "f"), _f("vy", "f"),
        _f("vz", "f"), _f("num_frames", "I"), _f("detection_camera_rot", "f", _M33),
        _f("detection_camera_trans", "f", 3), _f("detection_tag_index", "I"), _f("detection_camera_type", "I"),
        _f("drone_camera_rot", "f", _M33), _f("drone_camera_trans", "f", 3)), 148),
    1: OptionLayout("time", (_f("time", "I"),), 8),
    2: OptionLayout("raw_measures", (
        _f("raw_accs", "H", 3), _f("raw_gyros", "h", 3), _f("raw_gyros_110", "h", 2), _f("vbat_raw", "I"),
        _f("us_debut_echo", "H"), _f("us_fin_echo", "H"), _f("us_association_echo", "H"),
        _f("us_distance_echo", "H"), _f("us_courbe_temps", "H"), _f("us_courbe_valeur", "H"),
        _f("us_courbe_ref", "H"), _f("flag_echo_ini", "H"), _f("nb_echo", "H"), _f("sum_echo", "I"),
        _f("alt_temp_raw", "i"), _f("gradient", "h")), 52),
    3: OptionLayout("phys_measures", (
        _f("accs_temp", "f"), _f("gyro_temp", "H"), _f("phys_accs", "f", 3), _f("phys_gyros", "f", 3),
        _f("alim3V3", "I"), _f("vrefEpson", "I"), _f("vrefIDG", "I")), 46),
    4: OptionLayout("gyros_offsets", (_f("offset_g", "f", 3),), 16),
    5: OptionLayout("euler_angles", (_f("theta_a", "f"), _f("phi_a", "f")), 12),
    6: OptionLayout("references", (
        _f("ref_theta", "i"), _f("ref_phi", "i"), _f("ref_theta_I", "i"), _f("ref_phi_I", "i"),
        _f("ref_pitch", "i"), _f("ref_roll", "i"), _f("ref_yaw", "i"), _f("ref_psi", "i"), _f("vx_ref", "f"),
        _f("vy_ref", "f"), _f("theta_mod", "f"), _f("phi_mod", "f"), _f("k_v_x", "f"), _f("k_v_y", "f"),
        _f("k_mode", "I"), _f("ui_time", "f"), _f("ui_theta", "f"), _f("ui_phi", "f"), _f("ui_psi", "f"),
        _f("ui_psi_accuracy", "f"), _f("ui_seq", "i")), 88),
    7: OptionLayout("trims", (
        _f("angular_rates_trim_r", "f"), _f("euler_angles_trim_theta", "f"), _f("euler_angles_trim_phi", "f")), 16),
    8: OptionLayout("rc_references", (
        _f("rc_ref_pitch", "i"), _f("rc_ref_roll", "i"), _f("rc_ref_yaw", "i"), _f("rc_ref_gaz", "i"),
        _f("rc_ref_ag", "i")), 24),
    9: OptionLayout("pwm", (
        _f("motor", "B", 4), _f("sat_motor", "B", 4), _f("gaz_feed_forward", "f"), _f("gaz_altitude", "f"),
        _f("altitude_integral", "f"), _f("vz_ref", "f"), _f("u_pitch", "i"), _f("u_roll", "i"), _f("u_yaw", "i"),
        _f("yaw_u_I", "f"), _f("u_pitch_planif", "i"), _f("u_roll_planif", "i"), _f("u_yaw_planif", "i"),
        _f("u_gaz_planif", "f"), _f("current_motor", "H", 4), _f("altitude_prop", "f"),
        _f("altitude_der", "f")), 76),
    10: OptionLayout("altitude", (
        _f("altitude_vision", "i"), _f("altitude_vz", "f"), _f("altitude_ref", "i"), _f("altitude_raw", "i"),
        _f("obs_accZ", "f"), _f("obs_alt", "f"), _f("obs_x", "f", 3), _f("obs_state", "I"), _f("est_vb", "f", 2),
        _f("est_state", "I")), 56),
    11: OptionLayout("vision_raw", (
        _f("vision_tx_raw", "f"), _f("vision_ty_raw", "f"), _f("vision_tz_raw", "f")), 16),
    12: OptionLayout("vision_of", (_f("of_dx", "f", 5), _f("of_dy", "f", 5)), 44),
    13: OptionLayout("vision", (
        _f("vision_state", "I"), _f("vision_misc", "i"), _f("vision_phi_trim", "f"),
        _f("vision_phi_ref_prop", "f"), _f("vision_theta_trim", "f"), _f("vision_theta_ref_prop", "f"),
        _f("new_raw_picture", "i"), _f("theta_capture", "f"), _f("phi_capture", "f"), _f("psi_capture", "f"),
        _f("altitude_capture", "i"), _f("time_capture", "I"), _f("body_v", "f", 3), _f("delta_phi", "f"),
        _f("delta_theta", "f"), _f("delta_psi", "f"), _f("gold_defined", "I"), _f("gold_reset", "I"),
        _f("gold_x", "f"), _f("gold_y", "f")), 92),
    14: OptionLayout("vision_perf", (
        _f("time_szo", "f"), _f("time_corners", "f"), _f("time_compute", "f"), _f("time_tracking", "f"),
        _f("time_trans", "f"), _f("time_update", "f"), _f("time_custom", "f", 20)), 108),
    15: OptionLayout("trackers_send", (_f("locked", "i", 30), _f("point", "i", 60)), 364),
    16: OptionLayout("vision_detect", (
        _f("nb_detected", "I"), _f("type", "I", 4), _f("xc", "I", 4), _f("yc", "I", 4), _f("width", "I", 4),
        _f("height", "I", 4), _f("dist", "I", 4), _f("orientation_angle", "f", 4), _f("rotation", "f", 36),
        _f("translation", "f", 12), _f("camera_source", "I", 4)), 328),
    17: OptionLayout("watchdog", (_f("watchdog", "i"),), 8),
    18: OptionLayout("adc_data_frame", (_f("version", "I"), _f("data_frame", "B", 32)), 40),
    19: OptionLayout("video_stream", (
        _f("quant", "B"), _f("frame_size", "I"), _f("frame_number", "I"), _f("atcmd_ref_seq", "I"),
        _f("atcmd_mean_ref_gap", "I"), _f("atcmd_var_ref_gap", "f"), _f("atcmd_ref_quality", "I"),
        _f("out_bitrate", "I"), _f("desired_bitrate", "I"), _f("data", "i", 5), _f("tcp_queue_level", "I"),
        _f("fifo_queue_level", "I")), 65),
    20: OptionLayout("games", (_f("double_tap_counter", "I"), _f("finish_line_counter", "I")), 12),
    21: OptionLayout("pressure_raw", (
        _f("up", "i"), _f("ut", "h"), _f("Temperature_meas", "i"), _f("Pression_meas", "i")), 18),
    22: OptionLayout("magneto", (
        _f("mx", "h"), _f("my", "h"), _f("mz", "h"), _f("magneto_raw", "f", 3), _f("magneto_rectified", "f", 3),
        _f("magneto_offset", "f", 3), _f("heading_unwrapped", "f"), _f("heading_gyro_unwrapped", "f"),
        _f("heading_fusion_unwrapped", "f"), _f("magneto_calibration_ok", "B"), _f("magneto_state", "I"),
        _f("magneto_radius", "f"), _f("error_mean", "f"), _f("error_var", "f")), 75),
    23: OptionLayout("wind_speed", (
        _f("wind_speed", "f"), _f("wind_angle", "f"), _f("wind_compensation_theta", "f"),
        _f("wind_compensation_phi", "f"), _f("state_x", "f", 6), _f("magneto_debug", "f", 3)), 56),
    24: OptionLayout("kalman_pressure", (
        _f("offset_pressure", "f"), _f("est_z", "f"), _f("est_zdot", "f"), _f("est_bias_PWM", "f"),
        _f("est_biais_pression", "f"), _f("offset_US", "f"), _f("prediction_US", "f"), _f("cov_alt", "f"),
        _f("cov_PWM", "f"), _f("cov_vitesse", "f"), _f("bool_effet_sol", "i"), _f("somme_inno", "f"),
        _f("flag_rejet_US", "i"), _f("u_multisinus", "f"), _f("gaz_altitude", "f"), _f("Flag_multisinus", "i"),
        _f("Flag_multisinus_debut", "i")), 72),
    25: OptionLayout("hdvideo_stream", (
        _f("hdvideo_state", "I"), _f("storage_fifo_nb_packets", "I"), _f("storage_fifo_size", "I"),
        _f("usbkey_size", "I"), _f("usbkey_freespace", "I"), _f("frame_number", "I"),
        _f("usbkey_remaining_time", "I")), 32),
    26: OptionLayout("wifi", (_f("link_quality", "I"),), 8),
    # firmware 2.4.8 appends GPS data after these two fields; kept as ``_extra``
    27: OptionLayout("zimmu_3000", (_f("vzimmuLSB", "i"), _f("vzfind", "f")), 216),
})
OPTION_TAGS: Mapping[str, int] = MappingProxyType({lay.name: tag for tag, lay in OPTION_LAYOUTS.items()})
_STRUCTS: Mapping[int, struct.Struct] = MappingProxyType({tag: lay.struct for tag, lay in OPTION_LAYOUTS.items()})
_HEADER = struct.Struct("<IIII")
_OPTION_HEADER = struct.Struct("<HH")
_CHECKSUM = struct.Struct("<HHI")


@dataclass
class NavdataPacket:
    """One decoded navdata datagram. ``options`` maps option name to its fields (raw drone units)."""

    magic: int
    drone_state: int
    sequence: int
    vision_flag: int
    options: dict[str, dict[str, Any]] = field(default_factory=dict)
    option_order: list[tuple[int, int, int]] = field(default_factory=list)  # (tag, size, byte offset)
    checksum: int = 0
    size: int = 0

    def has(self, name: str) -> bool:
        return name in self.options

    @property
    def state_flags(self) -> dict[str, bool]:
        """The drone-state bit-field by name."""
        return {name: bool(self.drone_state >> i & 1) for i, name in enumerate(STATE_BITS)}

    @property
    def time_s(self) -> float | None:
        """Drone clock of the time option (s, wraps every 2048 s), or None without that option."""
        t = self.options.get("time")
        return None if t is None else navdata_time_to_s(int(t["time"]))

    def to_json(self) -> dict[str, Any]:
        """A JSON-able dict: header, decoded state bits, options in wire order, checksum, SI summary."""
        ctrl = self.options.get("demo", {}).get("ctrl_state")
        out: dict[str, Any] = {
            "header": f"0x{self.magic:08X}",
            "drone_state": f"0x{self.drone_state:08X}",
            "state": self.state_flags,
            "sequence": self.sequence,
            "vision_flag": self.vision_flag,
            "size_bytes": self.size,
            "option_tags": [[tag, size, off] for tag, size, off in self.option_order],
            "options": self.options,
            "checksum": self.checksum,
        }
        if ctrl is not None:
            out["control_state"] = CONTROL_STATES[ctrl] if ctrl < len(CONTROL_STATES) else f"unknown ({ctrl})"
        if self.time_s is not None:
            out["time_s"] = self.time_s
        out["si_flu"] = {str(m.sensor): m.data._asdict() for m in packet_measurements(self, 0)}
        return out


def navdata_time_to_s(raw: int) -> float:
    """Time option value to seconds: upper 11 bits seconds, lower 21 bits microseconds."""
    return (raw >> 21) + (raw & 0x1FFFFF) * 1e-6


def s_to_navdata_time(t_s: float) -> int:
    """Seconds (taken modulo 2048 s) to the time option's packed value."""
    us_total = int(round(t_s * 1e6)) % (2048 * 1_000_000)
    sec, us = divmod(us_total, 1_000_000)
    return (sec << 21) | us


def navdata_checksum(data: bytes | bytearray | memoryview) -> int:
    """Arithmetic sum of the bytes, as the uint32 the checksum option carries."""
    return sum(data) & 0xFFFFFFFF


def _unpack_option(tag: int, payload: bytes) -> dict[str, Any]:
    layout = OPTION_LAYOUTS[tag]
    st = _STRUCTS[tag]
    if len(payload) < st.size:
        raise NavdataTruncatedError(f"option {layout.name} (tag {tag}) has {len(payload)} payload bytes, "
                                    f"needs {st.size}")
    flat = st.unpack_from(payload)
    out: dict[str, Any] = {}
    i = 0
    for name, _, count in layout.fields:
        if count == 1:
            out[name] = flat[i]
        else:
            out[name] = list(flat[i:i + count])
        i += count
    if len(payload) > st.size:
        out["_extra"] = payload[st.size:].hex()
    return out


def decode_navdata(data: bytes | bytearray | memoryview, verify_checksum: bool = True) -> NavdataPacket:
    """Decode one navdata datagram; typed :class:`~fgslam.errors.NavdataError` subclasses on bad input."""
    buf = bytes(data)
    n = len(buf)
    if n < HEADER_SIZE:
        raise NavdataTruncatedError(f"datagram of {n} bytes is shorter than the 16-byte header")
    magic, state, seq, vision = _HEADER.unpack_from(buf, 0)
    if magic not in NAVDATA_MAGICS:
        raise NavdataHeaderError(f"bad magic 0x{magic:08X} (expected 0x55667788)")
    pkt = NavdataPacket(magic, state, seq, vision, size=n)
    off = HEADER_SIZE
    while True:
        if off + OPTION_HEADER_SIZE > n:
            raise NavdataTruncatedError(f"datagram ends at byte {n} before the checksum option")
        tag, size = _OPTION_HEADER.unpack_from(buf, off)
        if tag == CHECKSUM_TAG:
            if size != CHECKSUM_SIZE:
                raise NavdataOptionError(f"checksum option at byte {off} has size {size}, expected 8")
            if off + CHECKSUM_SIZE > n:
                raise NavdataTruncatedError(f"checksum option at byte {off} is cut off at byte {n}")
            pkt.checksum = struct.unpack_from("<I", buf, off + OPTION_HEADER_SIZE)[0]
            pkt.option_order.append((tag, size, off))
            if verify_checksum:
                expected = navdata_checksum(memoryview(buf)[:off])
                if expected != pkt.checksum:
                    raise NavdataChecksumError(f"checksum {pkt.checksum} != {expected} (sum of the first {off} bytes)")
            return pkt
        if size < OPTION_HEADER_SIZE:
            raise NavdataOptionError(f"option tag {tag} at byte {off} has size {size} < 4")
        if off + size > n:
            raise NavdataTruncatedError(f"option tag {tag} at byte {off} of size {size} runs past the end ({n} bytes)")
        payload = buf[off + OPTION_HEADER_SIZE: off + size]
        if tag in OPTION_LAYOUTS:
            pkt.options[OPTION_LAYOUTS[tag].name] = _unpack_option(tag, payload)
        else:
            pkt.options[f"unknown_{tag}"] = {"tag": tag, "_extra": payload.hex()}
        pkt.option_order.append((tag, size, off))
        off += size


def _pack_option(tag: int, values: Mapping[str, Any]) -> bytes:
    layout = OPTION_LAYOUTS[tag]
    flat: list[Any] = []
    for name, code, count in layout.fields:
        v = values.get(name, 0 if count == 1 else [0] * count)
        items = list(v) if count > 1 else [v]
        if len(items) != count:
            raise NavdataOptionError(f"option {layout.name}: field {name} needs {count} values, got {len(items)}")
        flat.extend(float(x) if code == "f" else int(x) for x in items)
    body = _STRUCTS[tag].pack(*flat)
    extra = values.get("_extra")
    if extra is not None:
        body += bytes.fromhex(extra)
    elif len(body) + OPTION_HEADER_SIZE < layout.size:
        body += bytes(layout.size - OPTION_HEADER_SIZE - len(body))
    return _OPTION_HEADER.pack(tag, len(body) + OPTION_HEADER_SIZE) + body


def encode_navdata(drone_state: int, sequence: int, options: Iterable[tuple[int | str, Mapping[str, Any]]],
                   vision_flag: int = 1, magic: int = NAVDATA_MAGIC) -> bytes:
    """A navdata datagram: header, the options in the given order (tag or name, fields), checksum.

    Missing fields are zero; options are padded to their firmware 2.4.8 size (:data:`OPTION_LAYOUTS`) unless
    ``_extra`` (hex) gives the trailing bytes. Unknown integer tags take their payload from ``_extra``.
    """
    parts = [_HEADER.pack(magic & 0xFFFFFFFF, drone_state & 0xFFFFFFFF, sequence & 0xFFFFFFFF,
                          vision_flag & 0xFFFFFFFF)]
    for key, values in options:
        tag = OPTION_TAGS[key] if isinstance(key, str) else int(key)
        if tag in OPTION_LAYOUTS:
            parts.append(_pack_option(tag, values))
        else:
            payload = bytes.fromhex(values.get("_extra", ""))
            parts.append(_OPTION_HEADER.pack(tag, len(payload) + OPTION_HEADER_SIZE) + payload)
    body = b"".join(parts)
    return body + _CHECKSUM.pack(CHECKSUM_TAG, CHECKSUM_SIZE, navdata_checksum(body))


def packet_to_options(pkt: NavdataPacket) -> list[tuple[int, dict[str, Any]]]:
    """The options of a decoded packet in wire order, ready for :func:`encode_navdata`."""
    by_name = pkt.options
    out: list[tuple[int, dict[str, Any]]] = []
    for tag, _, _ in pkt.option_order:
        if tag == CHECKSUM_TAG:
            continue
        name = OPTION_LAYOUTS[tag].name if tag in OPTION_LAYOUTS else f"unknown_{tag}"
        out.append((tag, by_name[name]))
    return out


def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


def packet_measurements(pkt: NavdataPacket, t_ns: int) -> list[Measurement]:
    """SI/FLU measurements of a packet at time ``t_ns`` (see the module docstring for the conversions).

    * NAVDATA and ATTITUDE from the demo option (battery %, ``state`` = major control state);
    * ALTITUDE, the raw sonar range, from raw_measures ``alt_temp_raw`` (mm), else altitude ``altitude_raw``;
    * IMU from phys_measures (calibrated: mg, deg/s). raw_measures' accelerometer and gyro are uncalibrated
      ADC counts (LSB) and are not turned into an IMU stream.

    Samples with non-finite values are left out (a corrupted float never reaches the estimator).
    """
    out: list[Measurement] = []
    demo = pkt.options.get("demo")
    if demo is not None:
        roll = demo["phi"] * MDEG_TO_RAD
        pitch = -demo["theta"] * MDEG_TO_RAD
        yaw = -demo["psi"] * MDEG_TO_RAD
        vx, vy, vz = demo["vx"] * MM_TO_M, -demo["vy"] * MM_TO_M, -demo["vz"] * MM_TO_M
        alt = demo["altitude"] * MM_TO_M
        if _finite(roll, pitch, yaw, vx, vy, vz):
            out.append(Measurement(t_ns, Sensor.NAVDATA, Navdata(vx, vy, vz, roll, pitch, yaw, alt,
                                                                 float(demo["vbat_flying_percentage"]),
                                                                 int(demo["ctrl_state"]))))
            out.append(Measurement(t_ns, Sensor.ATTITUDE, Attitude(roll, pitch, yaw)))
    raw = pkt.options.get("raw_measures")
    if raw is not None:
        out.append(Measurement(t_ns, Sensor.ALTITUDE, SonarAltitude(raw["alt_temp_raw"] * MM_TO_M)))
    elif "altitude" in pkt.options:
        out.append(Measurement(t_ns, Sensor.ALTITUDE, SonarAltitude(pkt.options["altitude"]["altitude_raw"] * MM_TO_M)))
    phys = pkt.options.get("phys_measures")
    if phys is not None:
        gx, gy, gz = (g * math.pi / 180.0 for g in phys["phys_gyros"])
        ax, ay, az = (a * GRAVITY_MPS2 * 1e-3 for a in phys["phys_accs"])
        if _finite(gx, gy, gz, ax, ay, az):
            out.append(Measurement(t_ns, Sensor.IMU, Imu(gx, -gy, -gz, ax, -ay, -az)))
    return out


def flu_to_demo(nav: Navdata) -> dict[str, Any]:
    """Demo-option fields (drone units, FRD) of an FLU/SI :class:`~fgslam.types.Navdata` (the inverse map)."""
    return {
        "ctrl_state": max(0, int(nav.state)) & 0xFFFF,
        "vbat_flying_percentage": int(nav.battery_pct) if math.isfinite(nav.battery_pct) else 0,
        "phi": nav.roll_rad / MDEG_TO_RAD, "theta": -nav.pitch_rad / MDEG_TO_RAD, "psi": -nav.yaw_rad / MDEG_TO_RAD,
        "altitude": int(round(nav.altitude_m / MM_TO_M)),
        "vx": nav.vx_mps / MM_TO_M, "vy": -nav.vy_mps / MM_TO_M, "vz": -nav.vz_mps / MM_TO_M,
    }


def flu_to_phys(imu: Imu) -> dict[str, Any]:
    """phys_measures fields (deg/s, mg, FRD) of an FLU/SI :class:`~fgslam.types.Imu`."""
    k_acc = 1e3 / GRAVITY_MPS2
    k_gyro = 180.0 / math.pi
    return {"phys_accs": [imu.ax_mps2 * k_acc, -imu.ay_mps2 * k_acc, -imu.az_mps2 * k_acc],
            "phys_gyros": [imu.wx_radps * k_gyro, -imu.wy_radps * k_gyro, -imu.wz_radps * k_gyro]}


# sequence numbers behind the newest that are still accepted: 64 datagrams, 320 ms of the drone's 200 Hz navdata,
# more than the driver's 150 ms merge buffer can still put in time order (an older one could not be placed)
SEQUENCE_WINDOW = 64


class SequenceFilter:
    """Drops duplicate and stale datagrams by sequence number; a datagram that arrives after a newer one (reordered
    or delayed by the link) is accepted when its number is new and within ``window`` of the newest
    (:attr:`newest_accepted` then says False: it does not carry the drone's current state).

    The drone restarts its numbering at 1 when a client (re)connects; :meth:`reset` forgets the numbers
    (the driver calls it on reconnect).
    """

    def __init__(self, window: int = SEQUENCE_WINDOW) -> None:
        self.window = int(window)
        self.last: int | None = None  # the newest accepted
        self.dropped = 0  # duplicates and numbers older than the window
        self.late = 0  # accepted behind the newest
        self.newest_accepted = False
        self._seen: collections.deque[int] = collections.deque(maxlen=max(self.window, 1))

    def accept(self, sequence: int) -> bool:
        self.newest_accepted = False
        if self.last is not None and sequence <= self.last:
            if sequence <= self.last - self.window or sequence in self._seen:
                self.dropped += 1
                return False
            self.late += 1
            self._seen.append(sequence)
            return True
        self.last = sequence
        self.newest_accepted = True
        self._seen.append(sequence)
        return True

    def reset(self) -> None:
        self.last = None
        self._seen.clear()


__all__ = [
    "CONTROL_STATES", "NAVDATA_MAGIC", "OPTION_LAYOUTS", "OPTION_TAGS", "STATE_BITS", "NavdataPacket",
    "OptionLayout", "SEQUENCE_WINDOW", "SequenceFilter", "decode_navdata", "encode_navdata", "flu_to_demo",
    "flu_to_phys",
    "navdata_checksum", "navdata_time_to_s", "packet_measurements", "packet_to_options", "s_to_navdata_time",
]
