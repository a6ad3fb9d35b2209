# The coach programme of suite.md §2 scaled to the `emu_trailer` preset (V_max = 250 km/h).
#
# Our choice (the spec gives only the coach programme): every speed of the
# coach programme times 250/160, rounded to 10 km/h: 120 -> 190, 160 -> 250,
# 100 (drag) -> 160, 50 -> 80.  The coach's 176 km/h tests (T04, T09: 1.1 V_max)
# would need 275 km/h, above the kernel's 250 km/h limit: they are left out.
# The coach's absolute wet limits (700 m in R, 730 m in P from 120 km/h) do not
# scale with speed, so T06 and P06 compare with the dry reference T01 instead,
# with the coach's own ratios: 1.5 (the +50 % rule) and 1.6 (730 m over a 453 m
# dry stop).  The soap patch and the sudden change keep their positions.
# Criteria vocabulary: see suite_coach.yaml.
suite: emu_trailer
preset: emu_trailer
reps: 10
repetition:
  noise_std: 0.05
  noise_corr_m: 10.0
  t_rest_rel: 0.2
tests:
  - {id: T01, kind: stop, mode: R, v0_kmh: 190, condition: dry, gradient_permille: 0,
     criteria: {silent: true}, note: "WSP silent; the dry reference s_dry(190)"}
  - {id: T02, kind: stop, mode: R, v0_kmh: 250, condition: dry, gradient_permille: 0,
     criteria: {silent: true}, note: "WSP silent; the dry reference s_dry(250)"}
  - {id: T06, kind: stop, mode: R, v0_kmh: 190, condition: low, gradient_permille: 0,
     criteria: {max_ratio_to: {test: T01, ratio: 1.5}, no_lock_above_kmh: 30}, note: "s <= 1.5 s(T01)"}
  - {id: T07, kind: stop, mode: R, v0_kmh: 250, condition: low, gradient_permille: 0,
     criteria: {max_ratio_to: {test: T02, ratio: 1.5}, no_lock_above_kmh: 30}, note: "s <= 1.5 s(T02)"}
  - {id: T12, kind: drag, mode: R, v0_kmh: 160, condition: low, gradient_permille: 0, drag_s: 20,
     criteria: {never_locked: true}, note: "hauled 20 s at constant 160 km/h, brake applied"}
  - {id: T18, kind: stop, mode: R, v0_kmh: 250, condition: dry, gradient_permille: 20,
     criteria: {silent: true}, note: "WSP silent uphill"}
  - {id: EN5, kind: stop, mode: R, v0_kmh: 190, condition: very_low, gradient_permille: 0,
     criteria: {no_lock_above_kmh: 30}, note: "soap; distance reported"}
  - {id: EN6, kind: stop, mode: R, v0_kmh: 80, condition: low, gradient_permille: 0,
     criteria: {no_lock_above_kmh: 30}, note: "low speed"}
  - {id: R12, kind: stop, mode: R, v0_kmh: 190, condition: dry, gradient_permille: -20,
     criteria: {silent: true}, note: "WSP silent; the dry reference for EN12"}
  - {id: EN12, kind: stop, mode: R, v0_kmh: 190, condition: low, gradient_permille: -20,
     criteria: {max_ratio_to: {test: R12, ratio: 1.5}, no_lock_above_kmh: 30}, note: "downhill, s <= 1.5 s(R12)"}
  - {id: EN13, kind: stop, mode: R, v0_kmh: 190, condition: low, gradient_permille: 20,
     criteria: {no_lock_above_kmh: 30}, note: "uphill"}
  - {id: P06, kind: stop, mode: P, v0_kmh: 190, condition: low, gradient_permille: 0,
     criteria: {max_ratio_to: {test: T01, ratio: 1.6}, no_lock_above_kmh: 30}, note: "brake mode P, s <= 1.6 s(T01)"}
  - {id: SOAP, kind: stop, mode: R, v0_kmh: 190, condition: soap_patch, gradient_permille: 0,
     criteria: {no_lock_above_kmh: 30}, note: "20 m of soap 200 m after onset"}
  - {id: SUD, kind: stop, mode: R, v0_kmh: 250, condition: sudden, gradient_permille: 0,
     criteria: {no_lock_above_kmh: 30}, note: "100 m of very low adhesion 300 m after onset"}
