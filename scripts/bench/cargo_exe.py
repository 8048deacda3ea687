#!/usr/bin/env python3
"""Build one bench or bin target in release mode and print (or return) the path of its executable.

The bench drivers are `[[bench]] harness = false` targets (`crates/<crate>/benches/`), whose
executables cargo names `deps/<name>-<hash>`; this asks cargo for the path instead of guessing it.

usage: python3 scripts/bench/cargo_exe.py bench|bin PACKAGE TARGET
Honours CARGO_TARGET_DIR like cargo itself.
"""
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def cargo_exe(kind, package, target, env=None):
    """Builds `--bench TARGET` (bench profile = release) or `--bin TARGET` (--release) of PACKAGE
    and returns the path of the executable cargo reports."""
    if kind == "bench":
        cmd = ["cargo", "bench", "--no-run"]
    elif kind == "bin":
        cmd = ["cargo", "build", "--release"]
    else:
        raise ValueError(f"kind must be bench or bin, not {kind!r}")
    cmd += ["--locked", "-q", "-p", package, f"--{kind}", target, "--message-format=json"]
    out = subprocess.run(cmd, cwd=ROOT, env=env, check=True, stdout=subprocess.PIPE, text=True).stdout
    for line in out.splitlines():
        msg = json.loads(line)
        if (msg.get("reason") == "compiler-artifact" and msg["target"]["name"] == target
                and msg.get("executable")):
            return msg["executable"]
    raise RuntimeError(f"cargo reported no executable for {kind} {target} of {package}")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    print(cargo_exe(*sys.argv[1:]))
