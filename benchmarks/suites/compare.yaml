# The compare benchmark's sets: tune on one, measure on another (docs/bench.md, "Tuning and evaluation sets").
#
#   python benchmarks/compare.py --suite benchmarks/suites/compare.yaml --set evaluation --out results/eval
#   python benchmarks/compare.py --suite benchmarks/suites/compare.yaml --set tuning --tune-ekf --out results/tune
#   fgslam bench 'benchmarks/suites/compare.yaml#evaluation' --out results/eval-bench
#
# Loading any set checks the whole file: the tuning set and the evaluation sets share no (flight, sim seed) and no
# generated-flight seed, and no evaluation set has a grid. Tuning entry points refuse an evaluation set.
# The shared keys below apply to every set; a set's own keys override them (mappings merged key by key).
name: compare
# TODO(merge, issue 21): add replace-fe and ekf-fe here once those methods exist (the ratios pick them up)
methods: [isam2, replace, ekf, vo, navdata]
baseline: replace
metric: ate_rmse_posyaw_m
timeout_s: 3600
sets:
  # what the defaults were (and are to be) tuned on: the named scenarios and the own 40 s flight that were always
  # used, and generated flights 1-5, with sim seeds the evaluation never uses
  tuning:
    role: tuning
    scenarios: [translate-y-2m, back-and-forth-y-2m, hover-60s, square-loop-4m]
    trajectories: [flights/own-40s.tum]   # benchmarks/compare.py's OWN_WAYPOINTS (own_trajectory_tum), 20 Hz
    flights: {generator: smooth, seeds: [1, 2, 3, 4, 5], duration_s: 40}
    seeds: [7, 8]
  # what the figures are reported on: flights no setting was chosen on, other sim seeds, the flat textured floor
  evaluation:
    role: evaluation
    flights: {generator: smooth, seeds: [101, 102, 103, 104, 105], duration_s: 40}
    seeds: [0, 1, 2]
  # the evaluation flights and seeds under harder conditions (still evaluation: nothing is tuned on it)
  stress:
    role: evaluation
    flights: {generator: smooth, seeds: [101, 102, 103, 104, 105], duration_s: 40}
    seeds: [0, 1, 2]
    # TODO(merge, issue 21): the stress settings are being added to the sim section now (fgslam simulate
    #   --world ramp|uneven|checkerboard, --noise-profile harsh, --exposure-ms 8). Replace the stand-in below by
    #   their config keys, e.g. (names to be checked against fgslam/config.py SimConfig at merge):
    #     sim: {world: ramp, noise_profile: harsh, camera: {exposure_ms: 8}}
    #   and add stress-uneven / stress-checkerboard sets the same way if wanted.
    # stand-in until then, today's keys: more image noise, neon flicker, noisier navdata velocity
    sim: {render: {noise_sigma_dn: 6.0, flicker: true}, sensors: {navdata_vel_noise_std_mps: 0.05}}
