#!/usr/bin/env python3
"""Longer fuzzing campaign over every input loader, reusing the property tests of the test suite.

Targets (the same properties as in CI, many more examples): the configuration (structure, YAML text,
random bytes) and recording manifests (structure, Recording.open on damaged folders) from
tests/test_fuzz_loaders.py; calibration loaders (TOML, Qualisys, OpenCV YAML) from
tests/test_calibration.py; BVH from tests/test_bvh.py; ZeroMQ message decoding from
tests/test_protocol.py. Each runs under Hypothesis with ``--examples`` examples; every call is counted
and timed, and any failure (an exception other than the loader's documented error type) is reported
with its falsifying example. Exit status 1 if any target failed.

    python scripts/fuzz_loaders.py --examples 3000 --json /tmp/fuzz.json
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
import traceback
from pathlib import Path

from hypothesis import HealthCheck, settings

ROOT = Path(__file__).resolve().parent.parent
TESTS = ROOT / "tests"

# (module, function, the kwargs it needs besides the drawn ones)
TARGETS = [
    ("test_fuzz_loaders", "test_config_structure_fuzz_only_config_error", ()),
    ("test_fuzz_loaders", "test_config_file_text_fuzz_only_config_error", ("tmp_path",)),
    ("test_fuzz_loaders", "test_config_random_bytes_only_config_error", ("tmp_path",)),
    ("test_fuzz_loaders", "test_manifest_structure_fuzz_only_recording_error", ("rec_dir",)),
    ("test_fuzz_loaders", "test_recording_open_fuzz_only_input_errors", ("rec_dir", "tmp_path")),
    ("test_calibration", "test_fuzz_toml_loader_raises_only_calibration_error", ("tmp_path",)),
    ("test_calibration", "test_fuzz_qca_loader_raises_only_calibration_error", ("tmp_path",)),
    ("test_calibration", "test_fuzz_opencv_loader_raises_only_calibration_error", ("tmp_path",)),
    ("test_bvh", "test_fuzz_mutated_text_raises_only_bvherror", ()),
    ("test_protocol", "test_fuzz_random_bytes", ()),
    ("test_protocol", "test_fuzz_byte_mutations", ()),
    ("test_protocol", "test_fuzz_structural_mutations", ()),
]


def load_module(name: str):
    sys.path.insert(0, str(TESTS))
    spec = importlib.util.spec_from_file_location(name, TESTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run_target(fn, examples: int, kwargs: dict, seed: int | None) -> dict:
    handle = fn.hypothesis
    inner = handle.inner_test
    st = {"examples": 0, "max_s": 0.0, "slow": 0}

    def counted(*a, **k):
        t = time.perf_counter()
        try:
            return inner(*a, **k)
        finally:
            dt = time.perf_counter() - t
            st["examples"] += 1
            st["max_s"] = max(st["max_s"], dt)
            st["slow"] += dt > 1.0

    handle.inner_test = counted
    # the tests carry their own @settings (CI sizes); override them in place for the campaign
    previous = getattr(fn, "_hypothesis_internal_use_settings", None)
    fn._hypothesis_internal_use_settings = settings(max_examples=examples, deadline=None, database=None,
                                                    suppress_health_check=list(HealthCheck))
    test = fn
    if seed is not None:
        from hypothesis import seed as hseed
        test = hseed(seed)(test)
    t0 = time.perf_counter()
    try:
        test(**kwargs)
        st["failure"] = None
    except BaseException as e:  # noqa: BLE001 - reported, the campaign goes on
        text = "".join(traceback.format_exception_only(type(e), e))
        st["failure"] = text if len(text) < 3000 else text[:1500] + "\n[...]\n" + text[-1500:]
    finally:
        handle.inner_test = inner
        if previous is not None:
            fn._hypothesis_internal_use_settings = previous
    st["seconds"] = round(time.perf_counter() - t0, 2)
    st["max_s"] = round(st["max_s"], 4)
    return st


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=2000, help="examples per target")
    ap.add_argument("--only", default=None, help="substring: run only matching targets")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    import logging
    logging.disable(logging.WARNING)
    results = {}
    with tempfile.TemporaryDirectory(prefix="trackerd-fuzz-") as tmp:
        tmp = Path(tmp)
        mods = {}
        rec_dir = None
        for mod_name, fn_name, needs in TARGETS:
            name = f"{mod_name}::{fn_name}"
            if args.only and args.only not in name:
                continue
            mod = mods.setdefault(mod_name, load_module(mod_name))
            kw = {}
            if "tmp_path" in needs:
                kw["tmp_path"] = Path(tempfile.mkdtemp(dir=tmp))
            if "rec_dir" in needs:
                if rec_dir is None:
                    rec_dir = mods["test_fuzz_loaders"].make_rec_dir(tmp / "rec")
                kw["rec_dir"] = rec_dir
            r = run_target(getattr(mod, fn_name), args.examples, kw, args.seed)
            results[name] = r
            print(f"{'FAIL' if r['failure'] else 'ok  '} {name}: {r['examples']} examples in {r['seconds']} s, "
                  f"slowest {r['max_s'] * 1000:.1f} ms, >1 s: {r['slow']}", flush=True)
            if r["failure"]:
                print("    " + r["failure"].replace("\n", "\n    "), flush=True)
    total = sum(r["examples"] for r in results.values())
    failed = [k for k, r in results.items() if r["failure"]]
    print(f"\n{total} examples over {len(results)} targets; {len(failed)} failed")
    if args.json:
        Path(args.json).write_text(json.dumps({"examples_per_target": args.examples, "total": total,
                                               "failed": failed, "targets": results}, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
