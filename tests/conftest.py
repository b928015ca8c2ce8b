"""Test-session settings shared by every test folder."""

import os

# OpenMP threads that spin while waiting cost a lot on small, shared CI machines (measured here: a
# small training step 22-27 s with spinning vs 1.1-1.3 s passive on a loaded 2-core box). Set before
# torch is imported; numerics are unaffected.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
