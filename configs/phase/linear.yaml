# No phase function: phase equals time, so the policy's speed (alpha) action has no effect and r_speed is 0
# ("MP with a linear phase" in Tables 4.1-4.4).
name: linear
