# What every cimorl-deploy expert shares (expert.*): its deadline and its planner's constants.
decentralised: true  # each vehicle plans in its own partial world from its (group, local_state), as a real vehicle must; false: one centralised plan from the privileged state (a comparison)
period_s: null     # seconds per control step the expert must fit; null: what is left of the loop's own tick (1 / mavlink.rate_hz)
margin_s: 0.005    # seconds kept free before the deadline (the env's work before the setpoint goes out)
smoothing: 0.25    # weight of the newest call in the expected latency (an exponential moving average)
forget: 0.99       # factor on the expected latency at each fallback: a slow spell is retried (1: never)
temperature: 0.1   # MPPI: lambda of softmax(-V_max / lambda)
branching: 4       # MONTS: children per node before it is fully expanded
c: [1.5, 0.5, 0.75]  # MONTS: c1, c2, c3 of the bonus
risk: 0.5          # p of the risk-sensitive V_max (several teams)
std_floor: 0.05
max_states: 65536
