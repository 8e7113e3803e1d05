"""Which PX4 figure is compared with which simulated one, scenario by scenario (used by
sim.conformance_table.rows; `add(scenario, figure, tolerance kind, px4, sim)`)."""

from __future__ import annotations

from sim import conformance as c
from sim import conformance_flights as cf


def build(ref: c.Reference, airframe, only, add) -> None:
    def want(scn):
        return only is None or scn in only

    def px4s(scn, wall_s):  # a recorded wall-clock duration in PX4 seconds
        return None if wall_s is None else wall_s / ref.wall_per_px4(scn)

    if want("takeoff"):
        j, s = ref.json("takeoff"), c.fly_takeoff(ref, airframe)
        u = j["ulog_precise"]
        add(
            "takeoff",
            "call → climb start (s)",
            "rel15",
            px4s("takeoff", j["takeoff_call_to_climb_start_s"]),
            s["takeoff_call_to_climb_start_s"],
        )
        add(
            "takeoff",
            "max climb rate (m/s)",
            "rel15",
            j["max_climb_rate_m_s"],
            s["max_climb_rate_m_s"],
        )
        add(
            "takeoff",
            "call → TAKEOFF ends (s)",
            "rel15",
            px4s("takeoff", u["takeoff_call_to_takeoff_end_s"]),
            s.get("takeoff_call_to_takeoff_end_s"),
        )
        add(
            "takeoff",
            "altitude when TAKEOFF ends (m)",
            "abs0.3",
            u["altitude_at_takeoff_end_m"],
            s.get("altitude_at_takeoff_end_m"),
        )
        add("takeoff", "max altitude (m)", "abs0.3", j["max_altitude_m"], s["max_altitude_m"])
        add("takeoff", "final altitude (m)", "abs0.3", j["final_altitude_m"], s["final_altitude_m"])
        add(
            "takeoff",
            "modes after takeoff()",
            "same",
            ["TAKEOFF", u["nav_state_after_takeoff"].replace("AUTO_LOITER", "HOLD")],
            [m.split()[0] for m in s["modes"][2:]],
        )
    if want("abort_after_takeoff"):
        j, s = ref.json("abort_after_takeoff"), c.fly_abort_after_takeoff(ref, airframe)
        add(
            "abort_after_takeoff",
            "call → climb start (s)",
            "rel15",
            px4s("abort_after_takeoff", j["takeoff_call_to_climb_start_s"]),
            s["takeoff_call_to_climb_start_s"],
        )
        add(
            "abort_after_takeoff",
            "max climb rate (m/s)",
            "rel15",
            j["max_climb_rate_m_s"],
            s["max_climb_rate_m_s"],
        )
        add(
            "abort_after_takeoff",
            "max altitude (m)",
            "abs0.3",
            j["max_altitude_m"],
            s["max_altitude_m"],
        )
        add(
            "abort_after_takeoff",
            "final altitude (m)",
            "abs0.3",
            j["final_altitude_m"],
            s["final_altitude_m"],
        )
        fs = j["final_state"]
        add(
            "abort_after_takeoff",
            "final state",
            "same",
            f"{fs['mode']} {'armed' if fs['armed'] else 'disarmed'}",
            s["final_mode_armed"],
        )
        add(
            "abort_after_takeoff",
            "HOLD ack",
            "same",
            [a["result"] for a in j["command_acks"] if a["command"] == 176][0],
            s["hold_ack"],
        )
        add("abort_after_takeoff", "messages", "same", [t["text"] for t in j["statustext"]],
            s["texts"])  # fmt: skip
    if want("offboard_entry"):
        e, s = ref.summary["offboard_entry"], c.fly_offboard_entry(ref, airframe)
        b2, cc, a = (
            e["b2_raw_DO_SET_MODE_offboard_without_setpoint"],
            e["c_raw_setpoints_1Hz_3s_then_DO_SET_MODE"],
            e["a_one_set_position_ned_then_start_immediately"],
        )
        add(
            "offboard_entry",
            "(b2) no setpoint: ack",
            "same",
            b2["command_acks_176"][0]["result"],
            s["b2_ack"],
        )
        add(
            "offboard_entry",
            "(b2) no setpoint: message",
            "same",
            [t["text"] for t in b2["statustext"]],
            s["b2_text"],
        )
        add(
            "offboard_entry",
            "(c) 1 Hz setpoints: ack",
            "same",
            cc["command_acks_176"][0]["result"],
            s["c_ack"],
        )
        add(
            "offboard_entry",
            "(c) mode 0.6 s after",
            "same",
            cc["notes"][0]["mode"],
            s["c_mode_0.6s_after"],
        )
        fs_t = next(x["t_s"] for x in cc["px4_internal_ulog"] if "console" in x)
        last_sp = cc["command_acks_176"][0]["t_s"] - 0.1
        add(
            "offboard_entry",
            "(c) last setpoint → failsafe (s)",
            "abs0.3",
            px4s("offboard_entry", fs_t - last_sp),
            s["c_loss_after_last_setpoint_s"],
        )
        add(
            "offboard_entry",
            "(c) failsafe message",
            "same",
            [t["text"] for t in cc["statustext"]],
            s["c_failsafe_text"],
        )
        add(
            "offboard_entry",
            "(c) Hold during failsafe: ack",
            "same",
            cc["command_acks_176"][1]["result"],
            s["c_hold_ack"],
        )
        add(
            "offboard_entry",
            "(a) one setpoint, start: ack",
            "same",
            a["command_acks_176"][0]["result"],
            s["a_ack"],
        )
        add(
            "offboard_entry",
            "(a) mode 1 s after",
            "same",
            a["notes"][0]["mode"],
            s["a_mode_1s_after"],
        )
    if want("position_step"):
        j, s = ref.json("position_step"), c.fly_position_step(ref, airframe)
        add("position_step", "max speed (m/s)", "rel5", j["max_speed_m_s"], s["max_speed_m_s"])
        add("position_step", "overshoot (m)", "abs0.3", j["overshoot_m"], s["overshoot_m"])
        for k in ("t_63pct_s", "t_90pct_s", "settle_time_2pct_band_s"):
            add("position_step", k, "rel15", px4s("position_step", j[k]), s[k])
    if want("velocity_horizontal"):
        j, s = ref.json("velocity_horizontal")["segments"], c.fly_velocity_horizontal(ref, airframe)
        for seg in ("north_5", "north_8", "north_12"):
            add(
                "velocity_horizontal",
                f"{seg} top speed (m/s)",
                "rel5",
                j[seg]["achieved_max_m_s"],
                s[f"{seg}.achieved_max_m_s"],
            )
            add(
                "velocity_horizontal",
                f"{seg} t to 50 % (s)",
                "rel15",
                px4s("velocity_horizontal", j[seg]["t_to_50pct_s"]),
                s[f"{seg}.t_to_50pct_s"],
            )
        for seg in ("stop_from_5", "stop_from_8", "stop_from_12"):
            for k in ("v_at_1s_m_s", "v_at_3s_m_s"):
                add("velocity_horizontal", f"{seg} {k}", "rel15", j[seg][k], s[f"{seg}.{k}"])
    if want("velocity_vertical"):
        j, s = ref.json("velocity_vertical")["segments"], c.fly_velocity_vertical(ref, airframe)
        k = "achieved_vd_mean_last_1p5s_m_s"
        for seg in ("climb_3", "climb_5", "descend_1.5"):
            add("velocity_vertical", f"{seg} speed (m/s)", "rel5", j[seg][k], s[f"{seg}.{k}"])
        add(
            "velocity_vertical",
            "descend_3 speed (m/s)",
            "range",
            (j["descend_1.5"][k], j["descend_3"][k]),
            s[f"descend_3.{k}"],
        )
        for seg in ("climb_3", "descend_1.5"):
            add(
                "velocity_vertical",
                f"{seg} t to 90 % (s)",
                "rel15",
                px4s("velocity_vertical", j[seg]["t_to_90pct_s"]),
                s[f"{seg}.t_to_90pct_s"],
            )
    for scn in ("trajectory_line_6", "trajectory_line_9", "trajectory_line_11",
                "trajectory_circle_6"):  # fmt: skip
        if not want(scn):
            continue
        j, s = ref.json(scn), cf.fly_trajectory(ref, scn, airframe)
        add(
            scn,
            "cruise speed mean (m/s)",
            "rel5",
            j["cruise_achieved_speed_mean_m_s"],
            s["cruise_achieved_speed_mean_m_s"],
        )
        add(scn, "max speed (m/s)", "rel5", j["max_speed_overall_m_s"], s["max_speed_overall_m_s"])
        add(
            scn,
            "cruise along-track error (m)",
            "track",
            j["cruise_along_track_error_mean_m"],
            s["cruise_along_track_error_mean_m"],
        )
        add(
            scn,
            "cruise cross-track rms (m)",
            "track",
            j["cruise_cross_track_error_rms_m"],
            s["cruise_cross_track_error_rms_m"],
        )
    if want("land"):
        j, s = ref.json("land"), cf.fly_land(ref, airframe)
        j_land = j
        u = j["ulog_precise"]
        add(
            "land",
            "max descent rate (m/s)",
            "rel15",
            j["max_descent_rate_m_s"],
            s["max_descent_rate_m_s"],
        )
        for band, v in j["mean_descent_rate_by_altitude_band_m_s"].items():
            if f"descent_{band}_m_s" in s:
                add("land", f"descent {band} (m/s)", "rel25", v, s[f"descent_{band}_m_s"])
        add(
            "land",
            "land() → landed (s)",
            "rel15",
            px4s("land", u["land_call_to_land_detected_s"]),
            s["t_land_detected_s"],
        )
        add(
            "land",
            "land() → disarmed (s)",
            "rel15",
            px4s("land", u["land_call_to_disarm_s"]),
            s["t_disarm_s"],
        )
        add(
            "land",
            "landed → disarmed (s)",
            "abs0.3",
            px4s("land", u["land_detected_to_disarm_s"]),
            s["land_detected_to_disarm_s"],
        )
        add(
            "land",
            "modes",
            "same",
            [
                m["mode"].replace("AUTO.LOITER", "HOLD").replace("AUTO.", "")
                + (" armed" if m["armed"] else " disarmed")
                for m in j["mode_transitions"][1:]
            ],
            s["modes"],
        )
        add("land", "messages", "same", [t["text"] for t in j_land["statustext"]], s["texts"])
    if want("offboard_loss"):
        j, s = ref.json("offboard_loss"), cf.fly_offboard_loss(ref, airframe)
        u = j["ulog_precise"]
        gc = [x["t_s"] for x in j["px4_internal_ulog"] if x.get("land_detector", {}).get("landed")]
        add(
            "offboard_loss",
            "loss → failsafe mode (s)",
            "abs0.3",
            px4s("offboard_loss", u["loss_to_nav_state_change_s"]),
            s["loss_to_nav_state_change_s"],
        )
        add("offboard_loss", "mode entered", "same", j["mode_entered"], s["mode_entered"])
        add(
            "offboard_loss",
            "descent rate (m/s)",
            "rel5",
            j["descent_rate_mean_while_descending_m_s"],
            s["descent_rate_mean_while_descending_m_s"],
        )
        add(
            "offboard_loss",
            "loss → landed (s)",
            "rel15",
            px4s("offboard_loss", gc[0]),
            s["t_land_detected_from_loss_s"],
        )
        add(
            "offboard_loss",
            "loss → disarmed (s)",
            "rel15",
            px4s("offboard_loss", u["loss_to_disarm_s"]),
            s["loss_to_disarm_s"],
        )
        add(
            "offboard_loss",
            "landed → disarmed (s)",
            "abs0.3",
            px4s("offboard_loss", u["loss_to_disarm_s"] - gc[0]),
            None
            if s["loss_to_disarm_s"] is None or s["t_land_detected_from_loss_s"] is None
            else s["loss_to_disarm_s"] - s["t_land_detected_from_loss_s"],
        )
        add(
            "offboard_loss",
            "mode after disarm",
            "same",
            j["mode_transitions"][-1]["mode"],
            s["mode_after_disarm"],
        )
    if want("offboard_1hz_stream"):
        j, s = ref.json("offboard_1hz_stream"), cf.fly_offboard_1hz_stream(ref, airframe)
        add(
            "offboard_1hz_stream",
            "DO_SET_MODE after 4th: ack",
            "same",
            j["command_acks"][0]["result"],
            s["ack"],
        )
        add(
            "offboard_1hz_stream",
            "modes while streaming",
            "same",
            ["OFFBOARD"],
            s["modes_while_streaming"],
        )
        fs_t = next(x["t_s"] for x in j["px4_internal_ulog"] if "console" in x)
        add(
            "offboard_1hz_stream",
            "last setpoint → failsafe (s)",
            "abs0.3",
            px4s("offboard_1hz_stream", fs_t - j["setpoint_times_s"][-1]),
            s["loss_after_last_setpoint_s"],
        )
