# Faults on every vehicle agent's received plans (commander/agent/exchange_faults.py): each plan
# becomes visible 50 ms after it arrives, and 5 % of them are lost (drawn per agent from the
# seed). The acceptance case of the distributed Net-MPC: the paper missions within 3x of the
# central controller's metric. `swarm demo --distributed MISSION --exchange-faults THIS_FILE`,
# or the same fields in a mission's `exchange_faults:` section.
delay: 0.05
loss: 0.05
seed: 1
