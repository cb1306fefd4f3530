"""The exported C equals the Python/CasADi model (compiled with strict flags, loaded back)."""

from __future__ import annotations

import ctypes
import dataclasses
import hashlib
import json
import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest

from clfgmr import ControlStep, CorridorPull, OutputExistsError, SpeedEnvelope, model_hash
from clfgmr.codegen import ERROR_CODES, STRICT_CFLAGS, ExportError, compile_c, export_c, find_c_compiler
from clfgmr.zones import NoGoZones
from problems.toy import planted_model, random_model

from helpers import random_warp

pytestmark = pytest.mark.skipif(find_c_compiler() is None, reason="no C compiler (cc/gcc/clang) on this machine")

FUNCS = (("velocity", "v"), ("gmr_velocity", "v_gmr"), ("control", "u"), ("energy", "V"))
DP = ctypes.POINTER(ctypes.c_double)


def _states(model, n=10_000, seed=0):
    """Random states in the data region (internal |x| <= 1.5) and far beyond it (<= 30), plus the
    target itself and points 1e-12 from it."""
    rng = np.random.default_rng(seed)
    d, scale = model.n_dims, model.scaling.position_scale
    near = rng.uniform(-1.5, 1.5, (n // 2, d)) * scale
    far = rng.uniform(-30, 30, (n - n // 2 - 1 - 2 * d, d)) * scale
    tiny = np.vstack([1e-12 * np.eye(d), -1e-12 * np.eye(d)])
    return np.vstack([np.zeros((1, d)), tiny, near, far])


class Library:
    def __init__(self, path, prefix, n_dims):
        self.lib = ctypes.CDLL(str(path))
        self.n_dims = n_dims
        self.fns = {}
        for name, _ in FUNCS:
            fn = getattr(self.lib, f"{prefix}_{name}")
            fn.argtypes, fn.restype = [DP, DP], ctypes.c_int
            self.fns[name] = fn

    def call(self, name, x):
        n_out = 1 if name == "energy" else self.n_dims
        xi = np.ascontiguousarray(x, dtype=float)
        out = np.full(n_out, 7.0)
        code = self.fns[name](xi.ctypes.data_as(DP), out.ctypes.data_as(DP))
        return code, out


def _build(model, tmp_path, prefix="clfgmr_model"):
    result = export_c(model, tmp_path / "export", prefix=prefix)
    lib = compile_c([tmp_path / "export" / f"{prefix}.c"], tmp_path / f"lib{prefix}.so", shared=True)
    return result, Library(lib, prefix, model.n_dims)


@pytest.fixture(params=["planted-2d", "random-3d-K12", "random-2d-K1", "fitted-2d", "random-3d-envelope-rate-gain",
                        "random-3d-local-rest", "random-3d-no-go", "random-3d-warped"])
def model(request, planted_fit):
    if request.param == "random-3d-warped":  # V = W(tau(x)), three layers of 16 bumps, with the step guard and its slowdown
        base = random_model(3, 6, 1, seed=5)
        return dataclasses.replace(base, warp=random_warp(3, n_layers=3, n_centres=16, seed=5),
                                   control_step=ControlStep(0.1, slow=True), rho0_data=0.02, rest_at_target=True)
    if request.param == "planted-2d":
        return planted_model()
    if request.param == "random-2d-K1":  # one Gaussian: the log-sum-exp's largest is its own
        return random_model(2, 1, 1, seed=2)
    if request.param == "random-3d-K12":
        return random_model(3, 12, 1, seed=3)
    if request.param.startswith("random-3d-"):  # every optional term of the field, rho0_data and the step too
        base = random_model(3, 6, 1, seed=4)
        scale = base.scaling.position_scale
        pull = CorridorPull((0, 1), tuple((float(a * scale[0]), float(b * scale[1])) for a, b in
                                          ((-0.8, 0.1), (-0.4, 0.3), (0.2, -0.5), (0.6, 0.4))),
                            ((0.6, 0.8), (0.0, 1.0), (-0.8, 0.6), (1.0, 0.0)), (1.5, 2.0, 0.7, 1.1),
                            length=float(0.3 * scale[0]), time=0.8, radius=float(0.05 * scale[0]))
        model = dataclasses.replace(base, decay_rate=0.05, rho0_data=0.02, pull=pull,
                                    envelope=SpeedEnvelope(((0, 1), (2,)), (3.0, 0.5)), control_step=ControlStep(0.1))
        if request.param == "random-3d-envelope-rate-gain":
            return model
        model = dataclasses.replace(model, rest_radius=0.2)  # the local rest at the target
        if request.param == "random-3d-local-rest":
            return model
        # and no-go zones (a square with a hole, a triangle) turning the field along their walls
        sq = np.array([[0.3, 0.3], [0.9, 0.3], [0.9, 0.9], [0.3, 0.9]]) * scale[:2]
        hole = np.array([[0.5, 0.5], [0.5, 0.7], [0.7, 0.7], [0.7, 0.5]]) * scale[:2]
        tri = np.array([[-0.9, -0.2], [-0.5, -0.6], [-0.4, -0.1]]) * scale[:2]
        zones = NoGoZones(((sq, (hole,)), (tri, ())), float(0.02 * scale[0]))
        return dataclasses.replace(model, no_go=zones.modulation(influence=float(0.1 * scale[0]), corridor=pull))
    return planted_fit[1]


def test_compiled_functions_equal_the_python_model(model, tmp_path):
    """All four functions on 10^4 states, near the data and far beyond: the Python model's
    doubles, bit for bit (the same operations in the same order, compiled without fast-math; the
    Gaussians the C skips change no sum here, see test_the_c_skips_only_gaussians_below_the_floor)."""
    _, lib = _build(model, tmp_path)
    x = _states(model)
    ref = model.evaluate(x)
    for name, key in FUNCS:
        expected = ref[key].reshape(len(x), -1)
        got = np.zeros_like(expected)
        for i, xi in enumerate(x):
            code, got[i] = lib.call(name, xi)
            assert code == 0, (name, xi)
        np.testing.assert_array_equal(got, expected, err_msg=name)
    # the target is a rest point of the closed loop's Lyapunov function
    code, v_target = lib.call("energy", np.zeros(model.n_dims))
    assert code == 0 and v_target[0] == 0.0


def test_the_c_skips_only_gaussians_below_the_floor(tmp_path):
    """A Gaussian whose log-weight is more than 500 below the largest is left out of the C's sums
    (no exp, no expert): planted with an absurd expert (offset 1e250) so that its floored weight
    e^-500 shows, the C's v_gmr differs from the model's by that term and no more (the bound of
    clfgmr._cgated.GatedGMR: e_k |c_k| / S); where the Gaussian is within reach, the two agree bit
    for bit, absurd expert included."""
    from clfgmr import GuidanceModel, Scaling
    from clfgmr.gmr import RegressionGMM

    reg = RegressionGMM(priors=np.array([0.5, 0.5]), mu_x=np.array([[0.0, 0.0], [0.5, 0.5]]),
                        precision_chol=np.array([40.0 * np.eye(2), np.eye(2)]),
                        gains=np.array([-np.eye(2), -np.eye(2)]), offsets=np.array([[1e250, 0.0], [0.0, 0.0]]),
                        conditional_cov=np.tile(0.05 * np.eye(2), (2, 1, 1)))
    model = GuidanceModel(reg.to_joint(), np.eye(2), np.zeros((0, 2, 2)), np.zeros((0, 2)), Scaling.identity(2), 0.1)
    _, lib = _build(model, tmp_path)
    far, near = np.array([0.9, 0.8]), np.array([0.2, 0.1])  # Mahalanobis^2 / 2 from Gaussian 0: 1160, 40
    for x, skipped in ((far, True), (near, False)):
        want = model.evaluate(x)
        code, got = lib.call("gmr_velocity", x)
        assert code == 0
        if not skipped:
            np.testing.assert_array_equal(got, want["v_gmr"])
            continue
        expert_1 = -x + 0.0
        np.testing.assert_array_equal(got, expert_1)  # Gaussian 1 alone
        term = want["v_gmr"] - got  # the floored Gaussian's share in the model: e^-500 (c_0 - x) / (1 + e^-500)
        assert 0 < term[0] <= np.exp(-499) * 1e250 and abs(term[1]) <= 1e-300
        np.testing.assert_allclose(term[0], np.exp(-500) * 1e250, rtol=1e-12)


GATE_HARNESS = r"""
#include <stdio.h>
#include "PREFIX.c"
int main(void)
{
    double x[PREFIX_NX], m[64], q[64];
    int i;
    while (1) {
        for (i = 0; i < PREFIX_NX; ++i) if (scanf("%lf", &x[i]) != 1) return 0;
        PREFIX_gate(x, m, q);
        for (i = 0; i < K; ++i) printf("%.17g %.17g ", m[i], q[i]);
        printf("\n");
    }
}
"""


@pytest.mark.parametrize("n_dims, n_gaussians", [(3, 3), (2, 5), (1, 4), (3, 12)])
def test_the_c_gate_loops_give_the_models_exponents_bit_for_bit(tmp_path, n_dims, n_gaussians):
    """The C's gate (clfgmr._cgated.gate_source: loops over tables padded to an even number of
    Gaussians) against the model's own expressions, clfgmr.gmr.shifted_exponents and
    coverage_exponents, on states near and far (exponents at the floor), with the parameters
    where CasADi's expression leaves operations out (factors W_k with entries 0, 1 and -1). A
    mean component of exactly 0, where the model's expression folds two constants, makes the
    export use CasADi's own gate instead, with the same bits through gmr_velocity."""
    from clfgmr.gmr import coverage_exponents, shifted_exponents

    base = random_model(n_dims, n_gaussians, 1, seed=7)
    reg = base.gmm.to_regression()
    chol, mu = reg.precision_chol.copy(), reg.mu_x.copy()
    chol[0] = np.eye(n_dims)  # all ones on the diagonal, zeros below
    if n_dims > 1:
        chol[1][1, 0] = -1.0
        chol[-1][-1, 0] = 0.0
    reg = dataclasses.replace(reg, precision_chol=chol)
    model = dataclasses.replace(base, gmm=reg.to_joint(), rho0_data=0.05)  # with the coverage's exponents
    export_c(model, tmp_path / "export", prefix="g")
    assert "g_cg_gate" not in (tmp_path / "export" / "g_casadi.c").read_text()
    (tmp_path / "export" / "harness.c").write_text(GATE_HARNESS.replace("PREFIX", "g").replace(" K;", f" {n_gaussians};"))
    exe = compile_c([tmp_path / "export" / "harness.c"], tmp_path / "harness")
    x = _states(model, n=4000, seed=3)
    run = subprocess.run([str(exe)], input="\n".join(" ".join(repr(float(v)) for v in row) for row in x) + "\n",
                         capture_output=True, text=True, check=True)
    got = np.array([[float(v) for v in line.split()] for line in run.stdout.splitlines()]).reshape(len(x), n_gaussians, 2)
    params = model.field_parameters()
    xs = ca.SX.sym("x", n_dims)
    xi = xs * ca.DM(1 / model.scaling.position_scale)
    gate = ca.Function("gate", [xs], [shifted_exponents(xi, params.priors, params.mu_x, params.precision_chol),
                                      coverage_exponents(xi, params.mu_x, params.precision_chol)])
    m_ref, q_ref = (np.array(out).T for out in gate.map(len(x))(x.T))
    np.testing.assert_array_equal(got[:, :, 0], m_ref)
    np.testing.assert_array_equal(got[:, :, 1], q_ref)
    # states with Gaussians at the floor and states with none there, both plenty
    assert np.mean(np.any(m_ref == -500.0, axis=1)) > 0.2 and np.mean(np.all(m_ref > -500.0, axis=1)) > 0.2

    mu[0] = 0.0
    mu[-1][0] = 0.0
    zero_mean = dataclasses.replace(model, gmm=dataclasses.replace(reg, mu_x=mu).to_joint())
    _, lib = _build(zero_mean, tmp_path / "zero-mean", prefix="z")
    assert "z_cg_gate" in (tmp_path / "zero-mean" / "export" / "z_casadi.c").read_text()
    want = zero_mean.evaluate(x)["v_gmr"].reshape(len(x), -1)
    got_v = np.array([lib.call("gmr_velocity", xi)[1] for xi in x])
    np.testing.assert_array_equal(got_v, want)


def test_no_go_export_evaluates_each_cells_edges_only_with_the_same_bits(tmp_path):
    """The C switches over the cells of the zones' edge grid (the bare model far from every
    edge, a cell's edges only near them): on states off the grid, in far cells and in several
    near cells the velocity is the Python model's to the last bit."""
    from clfgmr.zones import edge_grid

    base = random_model(2, 5, 1, seed=6)
    scale = base.scaling.position_scale
    wall = np.array([[0.3, -0.2], [0.6, -0.2], [0.6, 0.5], [0.45, 0.1], [0.3, 0.5]]) * scale
    model = dataclasses.replace(base, no_go=NoGoZones(((wall, ()),), float(0.02 * scale[0])).modulation(
        influence=float(0.1 * scale[0])))
    _, lib = _build(model, tmp_path)
    loop = model.loop_settings().modulation
    grid = edge_grid(loop.segments, loop.cutoff())
    states = np.random.default_rng(7).uniform(-1.0, 1.0, (3000, 2)) * scale
    case = grid.case_of(states)
    assert (case == 0).sum() > 1000 and (case > 0).sum() > 200 and len(set(case[case > 0])) >= 3
    expected = model.velocity(states)
    bare = dataclasses.replace(model, no_go=None).velocity(states)
    assert not np.array_equal(expected[case > 0], bare[case > 0])  # the zones act near the wall
    for xi, want in zip(states, expected):
        code, got = lib.call("velocity", xi)
        assert code == 0 and np.array_equal(got, want), (xi, got, want)


def test_error_codes_and_zeroed_outputs(tmp_path):
    model = random_model(3, 4, 1, seed=1)
    _, lib = _build(model, tmp_path)
    for bad in (np.nan, np.inf, -np.inf):
        x = np.array([0.1, bad, 0.2])
        for name, _ in FUNCS:
            code, out = lib.call(name, x)
            assert code == ERROR_CODES["ERR_NONFINITE_INPUT"]
            assert np.all(out == 0.0)
    # so far away that V overflows: the C refuses instead of returning inf
    huge = np.full(3, 1e200)
    assert not np.isfinite(model.energy(huge))
    code, out = lib.call("energy", huge)
    assert code == ERROR_CODES["ERR_NONFINITE_OUTPUT"] and out[0] == 0.0
    # NULL pointers
    out = np.zeros(3)
    assert lib.fns["velocity"](None, out.ctypes.data_as(DP)) == ERROR_CODES["ERR_NULL"]
    x = np.zeros(3)
    assert lib.fns["velocity"](x.ctypes.data_as(DP), None) == ERROR_CODES["ERR_NULL"]


def test_input_and_output_may_alias(tmp_path):
    model = random_model(3, 5, 1, seed=2)
    _, lib = _build(model, tmp_path)
    x = np.array([3.0, -2.0, 1.5])
    _, expected = lib.call("velocity", x)
    buf = x.copy()
    assert lib.fns["velocity"](buf.ctypes.data_as(DP), buf.ctypes.data_as(DP)) == 0
    np.testing.assert_array_equal(buf, expected)


def test_header_and_manifest_describe_the_model(tmp_path):
    model = planted_model()
    result = export_c(model, tmp_path, prefix="harbour_law")
    header = (tmp_path / "harbour_law.h").read_text()
    assert "#define harbour_law_NX 2" in header
    assert f'#define harbour_law_MODEL_SHA256 "{model_hash(model)}"' in header
    for name, _ in FUNCS:
        assert f"int harbour_law_{name}(const double *x, double *" in header
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["model_sha256"] == model_hash(model)
    assert manifest["casadi_version"] == ca.__version__
    assert manifest["state"]["n_dims"] == 2
    assert set(manifest["files"]) == set(result.files) and "manifest.json" not in manifest["files"]
    for name, digest in manifest["files"].items():
        assert hashlib.sha256((tmp_path / name).read_bytes()).hexdigest() == digest
    # the serialized CasADi Function is the model's
    f = ca.Function.load(str(tmp_path / "harbour_law_guidance.casadi"))
    x = np.array([-0.4, 0.3])
    for got, key in zip(f(x), ("v", "v_gmr", "u", "V")):
        np.testing.assert_allclose(np.array(got).ravel(), np.ravel(model.evaluate(x)[key]), rtol=1e-14)


def test_export_refuses_to_overwrite_and_bad_prefixes(tmp_path):
    model = planted_model()
    export_c(model, tmp_path)
    before = (tmp_path / "clfgmr_model.h").read_bytes()
    with pytest.raises(OutputExistsError, match="would overwrite"):
        export_c(random_model(2, 3, 1), tmp_path)
    assert (tmp_path / "clfgmr_model.h").read_bytes() == before
    export_c(random_model(2, 3, 1), tmp_path, force=True)
    assert (tmp_path / "clfgmr_model.h").read_bytes() != before
    for bad in ("2fast", "my-model", "a b", "", "x" * 60, "abc\n", "abc\n#include <stdlib.h>"):
        with pytest.raises(ExportError, match="prefix"):
            export_c(model, tmp_path / "other", prefix=bad)


def test_two_models_link_into_one_program_without_global_state(tmp_path):
    """Distinct prefixes link together (the generated code is static), and the objects hold no
    writable data or bss symbols (no global mutable state)."""
    a, b = planted_model(), random_model(3, 4, 1)
    export_c(a, tmp_path / "a", prefix="law_a")
    export_c(b, tmp_path / "b", prefix="law_b")
    obj = tmp_path / "law_a.o"
    compile_c([tmp_path / "a" / "law_a.c"], obj, flags=[*STRICT_CFLAGS, "-c"])
    lib = compile_c([tmp_path / "a" / "law_a.c", tmp_path / "b" / "law_b.c"], tmp_path / "libboth.so", shared=True,
                    flags=[*STRICT_CFLAGS, f"-I{tmp_path / 'a'}", f"-I{tmp_path / 'b'}"])
    la, lb = Library(lib, "law_a", 2), Library(lib, "law_b", 3)
    np.testing.assert_array_equal(la.call("velocity", [0.2, -0.1])[1], a.velocity([0.2, -0.1]))
    np.testing.assert_array_equal(lb.call("velocity", [0.2, -0.1, 0.3])[1], b.velocity([0.2, -0.1, 0.3]))
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("nm not available to inspect the object's symbols")
    symbols = subprocess.run([nm, str(obj)], capture_output=True, text=True, check=True).stdout.split("\n")
    writable = [s for s in symbols if len(s.split()) == 3 and s.split()[1] in "BbDdCc"]
    assert writable == []
    exported = {s.split()[2] for s in symbols if len(s.split()) == 3 and s.split()[1] == "T"}
    # the four entry points, plus CasADi's small math helpers named after the generated file
    assert {f"law_a_{name}" for name, _ in FUNCS} <= exported
    assert all(name.startswith("law_a_") for name in exported), exported


def _run(exe, text):
    return subprocess.run([str(exe)], input=text, capture_output=True, text=True, timeout=60, check=False)


def test_example_program_prints_the_model_velocity(tmp_path):
    model = random_model(3, 6, 1, seed=4)
    export_c(model, tmp_path)
    make = shutil.which("make")
    if make is not None:
        proc = subprocess.run([make, "-C", str(tmp_path), f"CFLAGS={' '.join(STRICT_CFLAGS)}"], capture_output=True,
                              text=True, check=False)
        assert proc.returncode == 0, proc.stderr
        exe = tmp_path / "clfgmr_model_demo"
    else:
        exe = compile_c([tmp_path / "main.c", tmp_path / "clfgmr_model.c"], tmp_path / "clfgmr_model_demo")
    states = np.array([[1.0, -2.0, 0.5], [0.0, 0.0, 0.0], [12.5, 3.25, -0.75]])
    text = "# x y heading\n" + "\n".join(" ".join(repr(float(v)) for v in s) for s in states) + "\n\n1,2,3\n"
    proc = _run(exe, text)
    assert proc.returncode == 0, proc.stderr
    rows = np.array([[float(t) for t in line.split()] for line in proc.stdout.strip().split("\n")])
    expected = np.column_stack([model.velocity(np.vstack([states, [1, 2, 3]])), model.energy(np.vstack([states, [1, 2, 3]]))])
    np.testing.assert_array_equal(rows, expected)  # %.17g round-trips doubles exactly
    bad = _run(exe, "1 2\nnan 0 0\n1 2 3 4\n")
    assert bad.returncode == 1
    assert "line 1" in bad.stderr and "line 2: error code 2" in bad.stderr and "line 3" in bad.stderr


def test_example_program_under_address_and_undefined_behaviour_sanitizers(tmp_path):
    model = random_model(3, 12, 1, seed=5)
    export_c(model, tmp_path)
    flags = [*STRICT_CFLAGS, "-g", "-fsanitize=address,undefined", "-fno-omit-frame-pointer",
             "-fno-sanitize-recover=all"]
    try:
        exe = compile_c([tmp_path / "main.c", tmp_path / "clfgmr_model.c"], tmp_path / "demo_san", flags=flags)
    except RuntimeError as err:
        pytest.skip(f"the compiler does not support ASan/UBSan here: {str(err)[:200]}")
    probe = _run(exe, "0 0 0\n")
    if probe.returncode != 0 and "AddressSanitizer" in probe.stderr and "runtime error" not in probe.stderr:
        pytest.skip(f"ASan cannot run here: {probe.stderr[:200]}")
    states = [_states(model, 200, seed=9)]
    text = "\n".join(" ".join(repr(float(v)) for v in s) for s in np.vstack(states)) + "\ninf 0 0\nnan nan nan\n1e308 1e308 1e308\n"
    proc = _run(exe, text)
    assert "runtime error" not in proc.stderr and "Sanitizer" not in proc.stderr, proc.stderr[:2000]
    assert proc.returncode == 1  # the three bad lines are reported, nothing crashes
    assert len(proc.stdout.strip().split("\n")) == 200


HOSTILE_TEXT = (
    "east */ int injected = 1; /*",
    "north *\\\n/ int injected = 2; /*",          # backslash-newline splices '*' and '/'
    "m ??/\n*/ int injected = 3;",                  # a trigraph for the backslash
    "\u2028 \r\n#define clfgmr_model_NX 99 \x00 \x1b[2J \u00e9",
)


def _preprocessed(cc, header, tmp_path):
    path = tmp_path / "probe.c"
    path.write_text(f'#include "{header}"\n')
    return subprocess.run([cc, "-E", "-P", "-trigraphs", str(path)], capture_output=True, text=True, check=True).stdout


def test_hostile_model_text_cannot_reach_the_c_code(tmp_path):
    """Names, units, CRS, heading text and target values of a model (all from files) go into the
    header's comments only: with hostile strings (comment ends, line splices, trigraphs, control
    and non-ASCII characters) the preprocessed header equals that of a benign model, every line
    of the C text is printable ASCII, and the export still compiles under the strict flags."""
    from clfgmr.state import Frame, StateSpace, Target

    base = planted_model()
    benign = dataclasses.replace(base, state=StateSpace(2, names=("east", "north"), units=("m", "m"),
                                                        frame=Frame("EPSG:25830", Target(1.0, 2.0), "true")))
    hostile = dataclasses.replace(base, state=StateSpace(
        2, names=HOSTILE_TEXT[:2], units=HOSTILE_TEXT[2:], frame=Frame(HOSTILE_TEXT[0], Target(1.0, 2.0), HOSTILE_TEXT[1])))
    cc = find_c_compiler()
    outputs = []
    for label, m in (("benign", benign), ("hostile", hostile)):
        export_c(m, tmp_path / label)
        for name in ("clfgmr_model.h", "clfgmr_model.c", "main.c"):
            text = (tmp_path / label / name).read_text()
            assert all(line.isascii() and line.isprintable() for line in text.split("\n")), name
        compile_c([tmp_path / label / "clfgmr_model.c"], tmp_path / label / "lib.so", shared=True)
        pre = _preprocessed(cc, tmp_path / label / "clfgmr_model.h", tmp_path / label)
        outputs.append(pre.replace(model_hash(m), "HASH"))
    assert "injected" not in outputs[1]
    assert outputs[0] == outputs[1]


def test_all_caps_prefix_compiles(tmp_path):
    _, lib = _build(planted_model(), tmp_path, prefix="MODEL")
    code, v = lib.call("velocity", np.array([0.3, -0.2]))
    assert code == 0 and np.all(np.isfinite(v))
