"""What `make mutants` mutates: the tool's groups, the named Python bugs and the firmware's.

Three lists, each entry with the fast tests that must kill it:

- `GROUPS`: cosmic-ray mutates every operator it knows in the named safety functions of one
  module (all of it where `functions` is None) and runs that group's tests against each mutant;
- `NAMED`: the seven deliberate bugs of issue 17 (and a few more), each one text replacement in
  one Python file;
- `FIRMWARE`: C mutants of the firmware's safety checks (`firmware/src/main.c`), each rebuilt and
  run against the simavr tests that cover it.

A named mutant's `old` text must occur exactly once in its file (the runner refuses otherwise), so
a change of the code that moves it away shows up as an error here, not as a mutant that is
silently never applied.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Group:
    """One cosmic-ray session: a module, the functions of it to mutate, the tests that judge."""

    name: str
    module: str
    tests: tuple[str, ...]
    functions: tuple[str, ...] | None = None  # None: the whole module
    timeout_s: float = 60.0


@dataclass(frozen=True)
class Mutant:
    """One hand-written mutant: `old` replaced by `new` in `path`, killed by `tests`."""

    id: str
    path: str
    old: str
    new: str
    what: str
    tests: tuple[str, ...]
    timeout_s: float = 120.0


RIM = "tests/vision/test_rim_filter.py"
ACL_TESTS = (
    "tests/common/test_secure.py::test_the_acl_comes_from_the_endpoint_table",
    "tests/common/test_secure.py::test_a_new_endpoint_is_denied_until_granted",
    "tests/common/test_acl_grants.py",
)

GROUPS: tuple[Group, ...] = (
    Group("arm-protocol", "services/arm/protocol.py",
          ("tests/arm/test_protocol.py", "tests/arm/test_protocol_edges.py"),
          functions=("crc8", "encode", "decode", "feed", "parse_status", "host_silent",
                     "stopped", "moving")),
    Group("arm-jointmap", "services/arm/jointmap.py",
          ("tests/arm/test_jointmap.py", "tests/arm/test_jointmap_order.py"),
          functions=("check", "effective_limits", "servo_limits_deg", "to_servo", "from_servo",
                     "_ordered", "_unique_channels", "to_cdeg", "firmware_limits")),
    Group("ik-acceptance", "services/ik/solver.py",
          ("tests/ik/test_approach_acceptance.py", "tests/ik/test_acceptance.py"),
          functions=("_choose",), timeout_s=90.0),
    Group("journal-picks", "services/orchestrator/journal.py",
          ("tests/orchestrator/test_journal.py",),
          functions=("begin_pick", "finish_pick")),
    Group("vision-rim", "services/vision/picks.py", ("tests/vision/test_pick_filters.py", RIM),
          functions=("reject_reason",)),
    Group("acl", "colonypick/secure.py", ACL_TESTS,
          functions=("arm_motion", "_always", "grants", "_in_table_order")),
)

_STROKE = "tests/orchestrator/test_runner.py::"
NAMED: tuple[Mutant, ...] = (
    Mutant("ik-acceptance-50x", "services/ik/solver.py",
           "valid = err <= opt.tolerance_m\n",
           "valid = err <= 50 * opt.tolerance_m\n",
           "IK acceptance loosened 50x: a target a few mm outside the workspace is answered ok",
           ("tests/ik/test_acceptance.py",), timeout_s=90.0),
    Mutant("failed-pick-frees-its-well", "services/orchestrator/journal.py",
           'keep_slot = outcome == "picked" or r["phase"] in WELL_HELD_PHASES',
           'keep_slot = outcome == "picked"',
           "a pick that fails after its sample frees its well: the next colony is dispensed into "
           "the well that holds the failed one's sample",
           ("tests/orchestrator/test_journal.py",)),
    Mutant("unknown-aspirate-counted-done", "services/orchestrator/machine.py",
           "        if done is None:\n            raise RunFault(",
           "        if done is None:\n            return True\n            raise RunFault(",
           "'cannot tell whether the aspirate happened' counted as done: a colony journalled as "
           "sampled with no sample",
           (_STROKE + "test_an_aspirate_that_cannot_be_judged_after_a_crash_faults_instead_of"
            "_guessing",)),
    Mutant("syringe-held-sample-drawn-over", "services/orchestrator/machine.py",
           "held > 0.5 * self.cfg.aspirate_ul:", "held > 5 * self.cfg.aspirate_ul:",
           "the next colony is drawn on top of a failed pick's sample left in the syringe",
           (_STROKE + "test_a_sample_left_in_the_syringe_by_a_failed_pick_is_never_drawn_over",)),
    Mutant("stroke-done-at-half", "services/orchestrator/client.py",
           "STROKE_DONE = 0.9", "STROKE_DONE = 0.5",
           "a stroke lost mid-way is taken as done at half its volume (a short sample kept)",
           ("tests/orchestrator/test_stroke_rule.py",)),
    Mutant("stroke-not-done-at-half", "services/orchestrator/client.py",
           "STROKE_NOT_DONE = 0.1", "STROKE_NOT_DONE = 0.5",
           "a stroke that moved half its volume is taken as not done and sent again (drawn twice)",
           ("tests/orchestrator/test_stroke_rule.py",)),
    Mutant("backproject-onto-z0", "services/orchestrator/machine.py",
           "cam.backproject_to_height([[c.pick.u, c.pick.v]], base_t_cam, self.cfg.agar_z_m)",
           "cam.backproject_to_height([[c.pick.u, c.pick.v]], base_t_cam, 0.0)",
           "back-projection onto z = 0 instead of the agar height: every pick off by mm",
           ("tests/orchestrator/test_agar_height.py",)),
    Mutant("acl-drops-arm-syringe", "colonypick/secure.py",
           '_ALWAYS: tuple[str, ...] = ("arm/stop", "orchestrator/status")',
           '_ALWAYS: tuple[str, ...] = ("arm/stop", "orchestrator/status", "arm/syringe")',
           "the ACL no longer guards arm/syringe: every listed identity may draw and dispense",
           ACL_TESTS),
    Mutant("acl-drops-arm-home", "colonypick/secure.py",
           '_ALWAYS: tuple[str, ...] = ("arm/stop", "orchestrator/status")',
           '_ALWAYS: tuple[str, ...] = ("arm/stop", "orchestrator/status", "arm/home")',
           "the ACL no longer guards arm/home: every listed identity may home the arm",
           ACL_TESTS),
    Mutant("acl-drops-camera-and-ik", "colonypick/secure.py",
           'and (e.name == "info" or e.path in _ALWAYS))',
           'and (e.name == "info" or e.path in _ALWAYS or e.service in ("camera", "ik")))',
           "the ACL no longer guards the camera and ik queryables: every listed identity may "
           "capture and solve",
           ACL_TESTS),
    Mutant("acl-arm-motion-not-motion", "colonypick/secure.py",
           'ARM_SAFE: tuple[str, ...] = ("stop", "info")',
           'ARM_SAFE: tuple[str, ...] = ("stop", "info", "syringe", "home")',
           "arm/syringe and arm/home counted as endpoints that do not move the arm",
           ACL_TESTS),
    Mutant("rim-filter-off", "services/vision/picks.py",
           "if min(far, r_out) > dish.radius_px - edge_margin_px:",
           "if False:",
           "the dish-rim pick filter disabled: a colony straddling the rim becomes pickable",
           (RIM,)),
    Mutant("jointmap-lower-limit-off", "services/arm/jointmap.py",
           "limits = {name: self.joints[name].effective_limits() for name in self.names}",
           "limits = {name: (-1e9, self.joints[name].effective_limits()[1])"
           " for name in self.names}",
           "the service's joint-map check ignores every lower joint limit",
           ("tests/arm/test_jointmap.py",)),
)

_LIMITS = "tests/arm/test_firmware_limits.py"
_FW = "tests/arm/test_firmware.py"
_WD = "tests/arm/test_watchdog.py"
FIRMWARE: tuple[Mutant, ...] = (
    Mutant("fw-lower-limit-removed", "firmware/src/main.c",
           "if (a2 < lim_lo[a1] || a2 > lim_hi[a1]) {",
           "if (a2 > lim_hi[a1]) {",
           "the move's lower joint-limit check removed: a move below the soft limit is accepted",
           (_LIMITS,)),
    Mutant("fw-upper-limit-removed", "firmware/src/main.c",
           "if (a2 < lim_lo[a1] || a2 > lim_hi[a1]) {",
           "if (a2 < lim_lo[a1]) {",
           "the move's upper joint-limit check removed", (_LIMITS,)),
    Mutant("fw-lower-limit-off-by-one", "firmware/src/main.c",
           "if (a2 < lim_lo[a1] || a2 > lim_hi[a1]) {",
           "if (a2 < lim_lo[a1] - 1 || a2 > lim_hi[a1]) {",
           "one cdeg below the lower limit accepted", (_LIMITS,)),
    Mutant("fw-upper-limit-off-by-one", "firmware/src/main.c",
           "if (a2 < lim_lo[a1] || a2 > lim_hi[a1]) {",
           "if (a2 < lim_lo[a1] || a2 > lim_hi[a1] + 1) {",
           "one cdeg above the upper limit accepted", (_LIMITS,)),
    Mutant("fw-soft-limit-below-hard", "firmware/src/main.c",
           "if (a2 > a3 || a2 < ch_hard_lo[a1] || a3 > ch_hard_hi[a1]) {",
           "if (a2 > a3 || a3 > ch_hard_hi[a1]) {",
           "the host may set a soft lower limit below the hard one", (_LIMITS,)),
    Mutant("fw-soft-limit-above-hard", "firmware/src/main.c",
           "if (a2 > a3 || a2 < ch_hard_lo[a1] || a3 > ch_hard_hi[a1]) {",
           "if (a2 > a3 || a2 < ch_hard_lo[a1]) {",
           "the host may set a soft upper limit above the hard one (the syringe past its volume)",
           (_LIMITS,)),
    Mutant("fw-pulse-bound-scaled", "firmware/src/main.c",
           "* p / 18000.0f;", "* p / 17000.0f;",
           "pulses scaled past the pulse bounds (the hard limits give pulses beyond max_us)",
           (_LIMITS,)),
    Mutant("fw-pulse-min-shifted", "firmware/src/main.c",
           "float us = (float)ch_pmin[ch] + ", "float us = (float)ch_pmin[ch] - 20.0f + ",
           "every pulse 20 us short: the lower hard limit gives a pulse under min_us", (_LIMITS,)),
    Mutant("fw-checksum-ignored", "firmware/src/main.c",
           "if (crc != want) {", "if (0 && crc != want) {",
           "a frame with a bad checksum is executed",
           (_FW + "::test_garbage_and_bad_checksums_are_refused_and_nothing_moves",)),
    Mutant("fw-host-silence-off", "firmware/src/main.c",
           "if (moving_mask && silence_frames >= silence_limit) {",
           "if (0 && moving_mask && silence_frames >= silence_limit) {",
           "the host-silence watchdog never stops a motion", (_WD,)),
    Mutant("fw-host-silence-late", "firmware/src/main.c",
           "if (moving_mask && silence_frames >= silence_limit) {",
           "if (moving_mask && silence_frames >= 4 * silence_limit) {",
           "the host-silence watchdog trips at four times its timeout", (_WD,)),
    Mutant("fw-silent-moves-again", "firmware/src/main.c",
           "if (flags & F_HOST_SILENT) {", "if (0 && (flags & F_HOST_SILENT)) {",
           "after a host-silence stop a move is accepted before the host acknowledges it (F)",
           (_WD,)),
    Mutant("fw-retransmit-keeps-silence", "firmware/src/main.c",
           "\t\tsilence_frames = 0;\n\t\ttx_str(reply);", "\t\ttx_str(reply);",
           "a retransmitted frame does not count as the host being alive",
           ("tests/arm/test_watchdog_retransmit.py",)),
    Mutant("fw-hung-loop-no-reset", "firmware/src/main.c",
           "\twdt_enable(WDTO_250MS);\n\tsei();", "\tsei();",
           "the hung-loop watchdog never enabled: a hung main loop is never reset",
           (_WD + "::test_a_hung_main_loop_is_reset_by_the_hardware_watchdog",)),
    Mutant("fw-wdt-cause-not-reported", "firmware/src/main.c",
           "\tif (reset_cause & (1 << WDRF)) {\n\t\tflags |= F_WDT_RESET;",
           "\tif (0 && (reset_cause & (1 << WDRF))) {\n\t\tflags |= F_WDT_RESET;",
           "a watchdog reset is not reported as one (the host never hears the loop hung)",
           (_WD + "::test_a_hung_main_loop_is_reset_by_the_hardware_watchdog",
            _FW + "::test_a_reboot_sends_a_banner_with_the_watchdog_cause")),
)
