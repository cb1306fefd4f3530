"""The certificate (clfgmr.certify, clfgmr check): it passes what the structure guarantees, and
it fails — naming the check and the worst state — where a property is really broken."""

from __future__ import annotations

import dataclasses
import io
import re

import numpy as np
import pytest

from clfgmr import SpeedEnvelope, save_model
from clfgmr.certify import certify, data_box
from clfgmr.cli import main
from clfgmr.codegen import export_c, find_c_compiler
from problems import toy


@pytest.fixture(scope="module")
def guided():
    """A random 3-D model with a decay rate, a speed envelope on two groups and a weaker gain on
    the data (structural terms: the certificate must find them holding)."""
    base = toy.random_model(3, 5, 1, seed=21)
    return dataclasses.replace(base, decay_rate=0.2, envelope=SpeedEnvelope(((0, 1), (2,)), (3.0, 0.5)), rho0_data=0.02)


def test_the_structural_properties_pass_on_sampled_states(guided):
    cert = certify(guided, n_points=5000)
    names = {c.name: c for c in cert.checks}
    assert set(names) >= {"energy", "decrease", "rate", "speed[0, 1]", "speed[2]"}
    assert cert.passed, [c for c in cert.checks if not c.passed]
    assert names["speed[0, 1]"].value <= 3.0 * (1 + 1e-12) and names["speed[2]"].value <= 0.5 * (1 + 1e-12)
    assert names["rate"].value >= 1.0 - 1e-9
    assert cert.facts["spd"] and len(cert.facts["p0_eigenvalues"]) == 3 and cert.facts["rho0_data"] == 0.02
    assert cert.n_points == 5000 + 500
    # the envelope binds somewhere in three times the box: the check is not vacuous
    assert names["speed[0, 1]"].value > 0.9 * 3.0


def test_the_largest_jacobian_norm_matches_finite_differences(guided):
    cert = certify(guided, n_points=2000, control_period=1e3)
    step = next(c for c in cert.checks if c.name == "step")
    assert not step.passed and step.worst_state is not None  # a 1000 s step is not stable
    x = np.array(step.worst_state)
    h = 1e-7 * np.linalg.norm(x)  # relative: the worst state may lie very close to the target
    jac = np.column_stack([(guided.velocity(x + h * e) - guided.velocity(x - h * e)) / (2 * h) for e in np.eye(3)])
    norm = np.linalg.norm(jac, 2)
    assert cert.extra["steps"]["jacobian_norm_max"] == pytest.approx(norm, rel=1e-5)
    assert step.value == pytest.approx(1e3 * norm, rel=1e-5)
    assert cert.extra["steps"]["euler_stable_step_s"] == pytest.approx(2.0 / norm, rel=1e-5)


def test_the_data_box_recorded_by_the_fit_is_used():
    model = toy.planted_model()
    lo, hi = data_box(model)
    np.testing.assert_array_equal(hi, model.scaling.position_scale)  # no record: the scaling's extent
    boxed = dataclasses.replace(model, metadata={"data_box": {"lo": [-2.0, -1.0], "hi": [0.0, 1.0]}})
    cert = certify(boxed, n_points=1000)
    assert cert.box == ((-4.0, -3.0), (2.0, 3.0))  # three times the box, about its centre


@pytest.mark.skipif(find_c_compiler() is None, reason="needs a C compiler")
def test_the_c_check_catches_a_changed_coefficient(guided, tmp_path):
    export_c(guided, tmp_path / "c")
    cert = certify(guided, n_points=1000, c_dir=tmp_path / "c")
    assert next(c for c in cert.checks if c.name == "c_export").passed
    # change one digit of one coefficient in the generated CasADi source
    src = tmp_path / "c" / "clfgmr_model_casadi.c"
    text = src.read_text()
    match = re.search(r"(\d\.\d{6})(\d)", text)
    assert match is not None
    digit = str((int(match.group(2)) + 5) % 10)
    src.write_text(text[: match.start(2)] + digit + text[match.end(2):])
    save_model(guided, tmp_path / "m.json")
    out, err = io.StringIO(), io.StringIO()
    code = main(["check", str(tmp_path / "m.json"), "--c", str(tmp_path / "c"), "--points", "1000"], stdout=out, stderr=err)
    assert code == 4 and "c_export" in err.getvalue()
    assert "worst state" in out.getvalue()
    # and one of the closed loop's (the velocity's path: the first coefficient of its generated function)
    src.write_text(text)
    assert next(c for c in certify(guided, n_points=1000, c_dir=tmp_path / "c").checks if c.name == "c_export").passed
    body = re.search(r"return (casadi_f\d+)\(arg, res, iw, w, mem\);", text[text.index("int clfgmr_model_cg_loop("):])
    start = text.index(f"static int {body.group(1)}(")
    match = re.compile(r"(\d\.\d{6})(\d)").search(text, start)
    digit = str((int(match.group(2)) + 5) % 10)
    src.write_text(text[: match.start(2)] + digit + text[match.end(2):])
    check = next(c for c in certify(guided, n_points=1000, c_dir=tmp_path / "c").checks if c.name == "c_export")
    assert not check.passed and check.value > 1e-9


def test_check_command_json_and_exit_codes(guided, tmp_path):
    save_model(guided, tmp_path / "m.json")
    out, err = io.StringIO(), io.StringIO()
    code = main(["check", str(tmp_path / "m.json"), "--points", "2000", "--json", "-o", str(tmp_path / "cert.json")],
                stdout=out, stderr=err)
    assert code == 0, err.getvalue()
    from helpers import strict_json

    report = strict_json(out.getvalue())
    assert report["passed"] and {c["name"] for c in report["checks"]} >= {"energy", "decrease", "rate"}
    assert strict_json((tmp_path / "cert.json").read_text())["passed"]
    code = main(["check", str(tmp_path / "m.json"), "--points", "10"], stdout=out, stderr=err)
    assert code == 2 and "--points" in err.getvalue()


def test_fit_stores_the_cheap_certificate_and_export_c_refuses_a_failed_one(tmp_path):
    import json

    from clfgmr import load_model
    from clfgmr.data import example_path

    from helpers import rehash

    src = example_path("entry").read_text().splitlines()
    log = tmp_path / "small.csv"
    log.write_text("\n".join([src[0]] + src[1::10]) + "\n")
    out, err = io.StringIO(), io.StringIO()
    assert main(["fit", str(log), "-o", str(tmp_path / "m.json"), "--max-iter", "15", "--quiet"], stdout=out, stderr=err) == 0
    stored = load_model(tmp_path / "m.json").metadata["certificate"]
    assert stored["passed"] and stored["n_points"] == 11_000 and {"energy", "decrease", "rest"} <= set(stored["values"])
    # the same model, its certificate marked failed (as a fit whose check failed would store it)
    doc = json.loads((tmp_path / "m.json").read_text())
    doc["model"]["metadata"]["certificate"].update(passed=False, failed=["speed[0, 1]"])
    (tmp_path / "bad.json").write_text(json.dumps(rehash(doc)))
    code = main(["export-c", str(tmp_path / "bad.json"), "-o", str(tmp_path / "c")], stdout=out, stderr=err)
    assert code == 2 and "certificate failed (speed[0, 1])" in err.getvalue() and not (tmp_path / "c").exists()
    assert main(["export-c", str(tmp_path / "bad.json"), "-o", str(tmp_path / "c"), "--force", "--quiet"],
                stdout=out, stderr=err) == 0
    assert main(["export-c", str(tmp_path / "m.json"), "-o", str(tmp_path / "c2"), "--quiet"], stdout=out, stderr=err) == 0
