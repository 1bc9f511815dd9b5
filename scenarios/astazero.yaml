# The paper's field-trial scenario (Table II): a human-driven Volvo FH16 truck and the autonomous XC90 and
# S90 approach the AstaZero intersection on three roads and cross one at a time.
name: astazero-paper
intersection: astazero-intersection.yaml      # relative to this file; conflict area 15.33 m square (235 m^2)
cooperation_zone_radius: 300.0                # m, contains the start positions (overrides the file's)
duration_s: 60.0
controller_rate_hz: 100.0
law:                                          # finite-time consensus law
  alpha: 0.1
  h: 0.8                                      # s, time gap on the follower's own speed
  r: 10.0                                     # m, standstill distance
  include_length: true                        # gap = r + h v + length of the vehicle ahead
  topology: complete                          # or chain
  eps_p: 0.0                                  # m, boundary layer of the position term (0: exact law)
  eps_v: 0.0                                  # m/s, boundary layer of the speed term
  predict: false                              # predict neighbour states to the present
  j_max: null                                 # m/s^3 command jerk limit (null: off)
  exponents: homogeneous                      # sig(e)^a, sig(dv)^(2a/(1+a)): finite time (the README's
                                              # controller section); paper: the paper's sig(e)^(2a/(1+a)), sig(dv)^a
  # For delayed 5G data use `predict: true, eps_p: 1.0, eps_v: 0.5` (or `cic sim ... --predict --eps-p 1
  # --eps-v 0.5`): the exact law on sampled, delayed data is biased (neighbours look behind) and chatters;
  # see benchmarks/bench_controller.py for the conflict rates with and without.
comm:                                         # state sharing through the edge server
  rate_hz: 20.0
  delay_ms: 0.0
  jitter_ms: 0.0
  loss: 0.0
vehicles:                                     # p0: path position (m, negative before the centre)
  - whoami: FH16
    type: truck
    automation: human                         # a member and a neighbour, but not actuated
    path: south_north
    length: 7.8
    p0: -220.0
    v0: 10.0
    speed_profile: constant                   # holds its initial speed (10 m/s); or [[t_s, v_mps], ...]
    a_max: 1.0
    b_max: 4.0
    tau: 0.5                                  # s, first-order actuator lag
  - whoami: XC90
    type: car
    automation: autonomous
    path: west_east
    length: 4.6
    p0: -235.0
    v0: 9.7
    a_max: 2.0
    b_max: 4.0
    tau: 0.3
  - whoami: S90
    type: car
    automation: autonomous
    path: north_south
    length: 4.6
    p0: -250.0
    v0: 9.8
    a_max: 2.0
    b_max: 4.0
    tau: 0.3
monte_carlo:                                  # randomised initial states (independent, uniform)
  p0_range: [-290.0, -200.0]
  v0_range: [8.0, 12.0]
