"""The Rust runtime's capacities (`runtime/src/lib.rs`), refused here before a file is written.

`exporter/tests/test_limits.py` holds these to the Rust constants.
"""

K_MAX = 100  # longest context window K
S_MAX = 64  # widest observation
A_MAX = 16  # widest action
BINS_MAX = 64  # most histogram bins (COND_MAX)

# rows of the timestep embedding: every reference trains with max_ep_len 1000 (the envs' limit).
# Not a runtime capacity (a policy file says its own), but here so that the registry (archs.py)
# and the reference modules read it without importing each other.
MAX_EP_LEN = 1000
