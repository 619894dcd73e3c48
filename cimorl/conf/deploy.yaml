# cimorl-deploy: a cimorl-train checkpoint (or the scenario's scripted controller, policy=scripted)
# flies MAVLink vehicles (docs/mavlink.md). `--dry-run` (or dry_run=true) flies the shipped
# vehicle simulator on free loopback ports instead.
defaults:
  - _schema/deploy@_here_
  - env: resource    # policy=scripted only (a checkpoint brings its own env)
  - expert: none     # none | mppi | monts: an expert plans each step's action when it fits the period
  - _self_

policy: checkpoint   # checkpoint | scripted (the scenario's scripted controller, no checkpoint)
checkpoint: null     # a checkpoint.pt written by cimorl-train (policy=checkpoint)
out: outputs/deploy/${now:%Y-%m-%d}/${now:%H-%M-%S}
dry_run: false       # true: the shipped simulator (no vehicles needed)
connections: null    # one pymavlink connection string per vehicle, vehicle v = agent v % n of team v // n
host: 127.0.0.1      # with connections=null: udpin:<host>:<base_port + v>
base_port: 14550
steps: null          # control steps at mavlink.rate_hz; null: the env's max_steps
seed: 0              # the mission's start, sampled by the scenario
weights: null        # [K] preference of policies that act from given weights (MOMAPPO, MO-MIX)
exchanges: 1         # weight-ODE neighbour exchanges per control step (one radio message); null: as trained
arena:               # arena [-1, 1]^dim -> NED metres: x north, y east, z up; 2-D flies at center's altitude
  center: [0.0, 0.0, -10.0]
  scale: 10.0        # metres per arena unit
mavlink:             # MAVLinkConfig: timing, start-up and failsafes (seconds, metres)
  rate_hz: 20.0
  heartbeat_timeout: 5.0
  ack_timeout: 1.5
  custom_mode: 4     # ArduCopter GUIDED; PX4 OFFBOARD is 393216 (6 << 16)
  takeoff: true
  start_tolerance: 0.05
  start_timeout: 10.0
  stale_after: 0.25
  tick_tolerance: 0.25  # periods a wake-up or measurement may trail its tick before an overrun
  link_lost_after: 1.0
  land_after: 2.0
  safety_radius: 0.5
  geofence: null     # [[n, e, d] low, [n, e, d] high]; null: the arena box
  shutdown: land     # land | hold

hydra:
  run:
    dir: ${out}
  output_subdir: null
  job:
    chdir: false
