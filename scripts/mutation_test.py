#!/usr/bin/env python
"""Mutation testing of the model layer: small deliberate bugs, one at a time,
and whether the default model test run notices.

    python scripts/mutation_test.py                              # the six modules, sampled
    python scripts/mutation_test.py --modules basis,scaling --max-per-module 0   # all mutants

Each mutant is one AST edit of one module of ``tacpromp_torch`` (an arithmetic operator swapped,
a comparison flipped, a numeric constant changed, a unary minus dropped, ``and``/``or`` swapped,
a boolean constant negated, ``min``/``max`` swapped), written into a scratch copy of the
repository (the working tree is never touched). ``pytest -q -x tests/model`` runs on it with a
timeout; a failing (or timed-out) run kills the mutant. Prints the kill score per module and the
survivors (file:line and the edit) so a test can be written for them. Not part of CI (minutes).
"""
from __future__ import annotations

import argparse
import ast
import copy
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = ("basis", "scaling", "orientation", "conditioning", "em", "metrics")
SWAPS = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult,
         ast.Pow: ast.Mult, ast.FloorDiv: ast.Div, ast.Mod: ast.FloorDiv,
         ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt,
         ast.Eq: ast.NotEq, ast.NotEq: ast.Eq, ast.And: ast.Or, ast.Or: ast.And,
         ast.MatMult: ast.Mult}


def _docstring_nodes(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef)):
            body = getattr(node, "body", [])
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def mutants(source: str):
    """Yield (line, description, mutated source) for every mutation point of ``source``."""
    tree = ast.parse(source)
    docs = _docstring_nodes(tree)
    points = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.BinOp, ast.AugAssign)) and type(node.op) in SWAPS:
            points.append((node, "op"))
        elif isinstance(node, ast.BoolOp) and type(node.op) in SWAPS:
            points.append((node, "boolop"))
        elif isinstance(node, ast.Compare):
            for i, op in enumerate(node.ops):
                if type(op) in SWAPS:
                    points.append((node, ("cmp", i)))
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            points.append((node, "neg"))
        elif isinstance(node, ast.Constant) and id(node) not in docs:
            if isinstance(node.value, bool):
                points.append((node, "bool"))
            elif isinstance(node.value, (int, float)):
                points.append((node, "num"))
        elif isinstance(node, ast.Name) and node.id in ("min", "max"):
            points.append((node, "minmax"))
        elif isinstance(node, ast.Attribute) and node.attr in ("min", "max", "amin", "amax",
                                                                "clamp_min", "clamp_max"):
            points.append((node, "attr"))
    for index, (node, kind) in enumerate(points):
        mutated = copy.deepcopy(tree)
        target = [n for n in ast.walk(mutated)][[id(n) for n in ast.walk(tree)].index(id(node))]
        desc = _apply(target, kind)
        if desc is None:
            continue
        try:
            yield node.lineno, desc, ast.unparse(ast.fix_missing_locations(mutated))
        except Exception:  # noqa: BLE001 - an edit ast.unparse cannot write
            continue


def _apply(node, kind) -> str | None:
    if kind in ("op", "boolop"):
        old = type(node.op)
        node.op = SWAPS[old]()
        return f"{old.__name__} -> {type(node.op).__name__}"
    if isinstance(kind, tuple):
        i = kind[1]
        old = type(node.ops[i])
        node.ops[i] = SWAPS[old]()
        return f"{old.__name__} -> {type(node.ops[i]).__name__}"
    if kind == "neg":
        # -x -> x: replace the operand in place
        node.op = ast.UAdd()
        return "-x -> +x"
    if kind == "bool":
        node.value = not node.value
        return f"{not node.value} -> {node.value}"
    if kind == "num":
        old = node.value
        node.value = old + 1 if old == 0 else (old * 2 if isinstance(old, float) else old + 1)
        return f"{old!r} -> {node.value!r}"
    if kind == "minmax":
        old = node.id
        node.id = "max" if old == "min" else "min"
        return f"{old} -> {node.id}"
    if kind == "attr":
        pairs = {"min": "max", "max": "min", "amin": "amax", "amax": "amin",
                 "clamp_min": "clamp_max", "clamp_max": "clamp_min"}
        old = node.attr
        node.attr = pairs[old]
        return f".{old} -> .{node.attr}"
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--modules", default=",".join(MODULES))
    ap.add_argument("--max-per-module", type=int, default=25,
                    help="sample this many mutants per module (0: all)")
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tests", default="tests/model")
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))     # clean up the scratch copy
    scratch = Path(tempfile.mkdtemp(prefix="tacpromp-mutants-"))
    try:
        for item in ("tacpromp_torch", "tests", "pyproject.toml"):
            src = ROOT / item
            (shutil.copytree if src.is_dir() else shutil.copy)(src, scratch / item)
        env = {**os.environ, "PYTHONPATH": str(scratch), "OMP_NUM_THREADS": "1"}
        cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
               "-W", "ignore", args.tests]
        base = subprocess.run(cmd, cwd=scratch, env=env, capture_output=True, text=True,
                              timeout=args.timeout * 3)
        if base.returncode != 0:
            sys.exit("the unmutated tests fail:\n" + base.stdout[-2000:])
        rng = random.Random(args.seed)
        summary = {}
        for module in args.modules.split(","):
            path = scratch / "tacpromp_torch" / f"{module}.py"
            original = path.read_text()
            found = list(mutants(original))
            if args.max_per_module and len(found) > args.max_per_module:
                found = sorted(rng.sample(found, args.max_per_module), key=lambda m: m[0])
            killed, survivors = 0, []
            t0 = time.time()
            for line, desc, source in found:
                path.write_text(source)
                try:
                    run = subprocess.run(cmd, cwd=scratch, env=env, capture_output=True,
                                         timeout=args.timeout)
                    dead = run.returncode != 0
                except subprocess.TimeoutExpired:
                    dead = True
                finally:
                    path.write_text(original)
                killed += dead
                if not dead:
                    survivors.append(f"{module}.py:{line} {desc}")
                print(f"  {module}.py:{line:4d} {desc:24s} {'killed' if dead else 'SURVIVED'}",
                      flush=True)
            summary[module] = (killed, len(found), survivors, time.time() - t0)
        print("\nmodule         killed / mutants   score")
        total_k = total_n = 0
        for module, (k, n, surv, dt) in summary.items():
            total_k, total_n = total_k + k, total_n + n
            print(f"{module:14s} {k:6d} / {n:<7d}  {100 * k / max(n, 1):5.1f} %  ({dt:.0f} s)")
        print(f"{'all':14s} {total_k:6d} / {total_n:<7d}  {100 * total_k / max(total_n, 1):5.1f} %")
        for module, (_, _, surv, _) in summary.items():
            for s in surv:
                print("survived:", s)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
