"""Shared set-up of the experiment tests."""

import os
import secrets

# Ray reads its cluster token once per process: the local Ray of test_experiment and the
# Ray cluster of test_ray_cluster must get the same one, or the second cannot connect.
os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(32))
