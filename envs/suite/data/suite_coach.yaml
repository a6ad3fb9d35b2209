# The coach programme of suite.md §2 (preset `coach`, V_max = 160 km/h), as data.
#
# Loaded by envs.suite.programme.load_suite("coach") with yaml.safe_load.
# Each test: id, kind (stop | drag), mode (R | P), v0_kmh, condition (a name of
# envs.model.rail.CONDITIONS, suite.md §1), gradient_permille (+ uphill), drag_s
# (drag tests only), criteria, note.  Criteria (all optional, all must hold in
# every repetition for the test to pass):
#   silent: true              no WSP intervention: every commanded level +3, zero vent slots
#   max_distance_m: X         stopping distance <= X m
#   max_ratio_to: {test: ID, ratio: r}
#                             stopping distance <= r * mean stopping distance of test ID
#                             with no WSP (the vehicle's dry reference; ID is run too when
#                             not selected)
#   no_lock_above_kmh: V      no axle locked (circumferential speed < 2 km/h) while the
#                             vehicle runs faster than V km/h
#   never_locked: true        no axle locked at any time
suite: coach
preset: coach
reps: 10                      # seed 004 §3.4: ten repetitions
repetition:                   # suite.md §1: the perturbation of repetition k
  noise_std: 0.05             # [-] relative std of smooth noise on mu_min
  noise_corr_m: 10.0          # [m] its correlation length
  t_rest_rel: 0.2             # [-] t_rest scaled by a uniform factor in 1 +- 0.2
tests:
  - {id: T01, kind: stop, mode: R, v0_kmh: 120, condition: dry, gradient_permille: 0,
     criteria: {silent: true}, note: "WSP silent; the dry reference s_dry(120)"}
  - {id: T02, kind: stop, mode: R, v0_kmh: 160, condition: dry, gradient_permille: 0,
     criteria: {silent: true}, note: "WSP silent; the dry reference s_dry(160)"}
  - {id: T04, kind: stop, mode: R, v0_kmh: 176, condition: dry, gradient_permille: 0,
     criteria: {silent: true}, note: "WSP silent; the dry reference s_dry(176)"}
  - {id: T06, kind: stop, mode: R, v0_kmh: 120, condition: low, gradient_permille: 0,
     criteria: {max_distance_m: 700, no_lock_above_kmh: 30}, note: "wet limit 700 m"}
  - {id: T07, kind: stop, mode: R, v0_kmh: 160, condition: low, gradient_permille: 0,
     criteria: {max_ratio_to: {test: T02, ratio: 1.5}, no_lock_above_kmh: 30}, note: "s <= 1.5 s(T02)"}
  - {id: T09, kind: stop, mode: R, v0_kmh: 176, condition: low, gradient_permille: 0,
     criteria: {max_ratio_to: {test: T04, ratio: 1.5}, no_lock_above_kmh: 30}, note: "s <= 1.5 s(T04)"}
  - {id: T12, kind: drag, mode: R, v0_kmh: 100, condition: low, gradient_permille: 0, drag_s: 20,
     criteria: {never_locked: true}, note: "hauled 20 s at constant 100 km/h, brake applied"}
  - {id: T18, kind: stop, mode: R, v0_kmh: 160, condition: dry, gradient_permille: 20,
     criteria: {silent: true}, note: "WSP silent uphill"}
  - {id: EN5, kind: stop, mode: R, v0_kmh: 120, condition: very_low, gradient_permille: 0,
     criteria: {no_lock_above_kmh: 30}, note: "soap; distance reported"}
  - {id: EN6, kind: stop, mode: R, v0_kmh: 50, condition: low, gradient_permille: 0,
     criteria: {no_lock_above_kmh: 30}, note: "low speed"}
  - {id: R12, kind: stop, mode: R, v0_kmh: 120, condition: dry, gradient_permille: -20,
     criteria: {silent: true}, note: "WSP silent; the dry reference for EN12 (ours)"}
  - {id: EN12, kind: stop, mode: R, v0_kmh: 120, condition: low, gradient_permille: -20,
     criteria: {max_ratio_to: {test: R12, ratio: 1.5}, no_lock_above_kmh: 30}, note: "downhill, s <= 1.5 s(R12)"}
  - {id: EN13, kind: stop, mode: R, v0_kmh: 120, condition: low, gradient_permille: 20,
     criteria: {no_lock_above_kmh: 30}, note: "uphill"}
  - {id: P06, kind: stop, mode: P, v0_kmh: 120, condition: low, gradient_permille: 0,
     criteria: {max_distance_m: 730, no_lock_above_kmh: 30}, note: "brake mode P, wet limit 730 m"}
  - {id: SOAP, kind: stop, mode: R, v0_kmh: 120, condition: soap_patch, gradient_permille: 0,
     criteria: {no_lock_above_kmh: 30}, note: "20 m of soap 200 m after onset"}
  - {id: SUD, kind: stop, mode: R, v0_kmh: 160, condition: sudden, gradient_permille: 0,
     criteria: {no_lock_above_kmh: 30}, note: "100 m of very low adhesion 300 m after onset"}
