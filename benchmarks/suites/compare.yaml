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
# the like-for-like rows (isam2, replace-fe, ekf-fe: the new front-end's poses, all 0.3 s late) and the 2016 rows
methods: [isam2, replace-fe, ekf-fe, replace, ekf, vo, navdata]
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
  # the evaluation flights under conditions the estimator does not model (issue 21): each against its flat-world
  # row of the evaluation set (same flight, same sim seed); nothing is tuned on them
  stress-ramp:
    role: evaluation
    flights: {generator: smooth, seeds: [101, 102, 103, 104, 105], duration_s: 40}
    seeds: [0]
    methods: [isam2, ekf-fe]
    baseline: ekf-fe
    sim: {world: {floor: ramp}}
  stress-uneven:
    role: evaluation
    flights: {generator: smooth, seeds: [101, 102, 103, 104, 105], duration_s: 40}
    seeds: [0]
    methods: [isam2, ekf-fe]
    baseline: ekf-fe
    sim: {world: {floor: uneven}}
  stress-checkerboard:
    role: evaluation
    flights: {generator: smooth, seeds: [101, 102, 103, 104, 105], duration_s: 40}
    seeds: [0]
    methods: [isam2, ekf-fe]
    baseline: ekf-fe
    sim: {world: {floor: checkerboard}}
  stress-harsh:
    role: evaluation
    flights: {generator: smooth, seeds: [101, 102, 103, 104, 105], duration_s: 40}
    seeds: [0]
    methods: [isam2, ekf-fe]
    baseline: ekf-fe
    sim: {noise_profile: harsh}
  stress-blur:
    role: evaluation
    flights: {generator: smooth, seeds: [101, 102, 103, 104, 105], duration_s: 40}
    seeds: [0]
    methods: [isam2, ekf-fe]
    baseline: ekf-fe
    sim: {render: {exposure_ms: 8.0}}
  # the tuning flights under the same conditions: where a remedy for the stress worlds may be chosen (the
  # stress-* sets above only report); each against the tuning set's flat-world row of the same flight and seed
  tuning-harsh:
    role: tuning
    flights: {generator: smooth, seeds: [1, 2, 3, 4, 5], duration_s: 40}
    seeds: [7]
    methods: [isam2, ekf-fe]
    baseline: ekf-fe
    sim: {noise_profile: harsh}
  tuning-ramp:
    role: tuning
    flights: {generator: smooth, seeds: [1, 2, 3, 4, 5], duration_s: 40}
    seeds: [7]
    methods: [isam2, ekf-fe]
    baseline: ekf-fe
    sim: {world: {floor: ramp}}
  tuning-uneven:
    role: tuning
    flights: {generator: smooth, seeds: [1, 2, 3, 4, 5], duration_s: 40}
    seeds: [7]
    methods: [isam2, ekf-fe]
    baseline: ekf-fe
    sim: {world: {floor: uneven}}
  tuning-flat:
    role: tuning
    flights: {generator: smooth, seeds: [1, 2, 3, 4, 5], duration_s: 40}
    seeds: [7]
    methods: [isam2, ekf-fe]
    baseline: ekf-fe
