import json
import os

import numpy as np
import pytest

import fblin_gym._atomic as fblin_atomic
from fblin_gym.ident import (
    PNLSSModel,
    load_model,
    model_to_dict,
    save_model,
    table_b1_model,
    table_b2_model,
)
from fblin_gym.systems.basis import Basis


def model():
    rng = np.random.default_rng(0)
    return PNLSSModel(A=rng.standard_normal((3, 3)) / 3, B=rng.standard_normal(3),
                      C=rng.standard_normal(3) * 1e-3, D=1 / 3, E=rng.standard_normal((3, 2)) * 1e7,
                      exponents=(2, 3), dt=1 / 1024,
                      meta={"fit": {"err_nl_pct": np.float64(1.25), "nfev": np.int64(12)},
                            "data": {"seed": 3, "excited": np.arange(3)}, "source": "test"})


def test_roundtrip_is_exact(tmp_path):
    m = model()
    p = save_model(m, tmp_path / "m.json")
    m2 = load_model(p)
    for f in ("A", "B", "C", "E"):
        np.testing.assert_array_equal(getattr(m2, f), getattr(m, f))
    assert m2.D == m.D and m2.dt == m.dt and m2.exponents == m.exponents
    assert m2.meta == {"fit": {"err_nl_pct": 1.25, "nfev": 12},
                       "data": {"seed": 3, "excited": [0, 1, 2]}, "source": "test"}
    d = json.loads(p.read_text())
    assert d["format"] == "fblin_gym.pnlss" and d["version"] == 2
    assert d["basis"] == [{"kind": "pow", "p": 2}, {"kind": "pow", "p": 3}]
    assert "exponents" not in d
    assert d["fit"] == {"err_nl_pct": 1.25, "nfev": 12} and "fit" not in d["meta"]


def test_roundtrip_non_monomial_basis_and_env_overrides(tmp_path):
    m = model().replace(basis=Basis.parse("y^2, y|y|, tanh(y/0.001)"), E=np.ones((3, 3)),
                        meta={"env_overrides": {"kc": 2e8}, "source": "test"})
    p = save_model(m, tmp_path / "m.json")
    d = json.loads(p.read_text())
    assert d["basis"] == [{"kind": "pow", "p": 2}, {"kind": "spow", "p": 2},
                          {"kind": "tanh", "scale": 0.001}]
    assert d["env_overrides"] == {"kc": 2e8} and "env_overrides" not in d["meta"]
    m2 = load_model(p)
    assert m2.basis == m.basis and m2.meta == m.meta
    np.testing.assert_array_equal(m2.E, m.E)
    y = np.linspace(-3e-3, 3e-3, 7)
    np.testing.assert_array_equal(m2.zeta(y), m.zeta(y))


def test_version_1_files_still_load(tmp_path):
    """Format version 1 stored monomial exponents instead of a basis."""
    d = json.loads(json.dumps(model_to_dict(model())))
    d["version"] = 1
    d["exponents"] = [2, 3]
    del d["basis"], d["env_overrides"]
    m = load_model(write(tmp_path, d))
    assert m.exponents == (2, 3) and m.basis == Basis.powers(2, 3)
    np.testing.assert_array_equal(m.E, model().E)


def test_roundtrip_thesis_models_and_linear_model(tmp_path):
    for m in (table_b1_model(), table_b2_model(), table_b1_model().replace(
            E=np.zeros((2, 0)), exponents=(), meta={})):
        m2 = load_model(save_model(m, tmp_path / "t.json"))
        np.testing.assert_array_equal(m2.A, m.A)
        np.testing.assert_array_equal(m2.E, m.E)
        assert m2.exponents == m.exponents and m2.meta == m.meta


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "m.json"
    save_model(model(), p)
    before = p.read_bytes()

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(fblin_atomic.os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        save_model(table_b1_model(), p)
    monkeypatch.undo()
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["m.json"]  # no temporary file left behind
    # unserialisable meta is refused before anything is written
    with pytest.raises(ValueError, match="JSON"):
        save_model(model().replace(meta={"x": object()}), p)
    with pytest.raises(ValueError, match="JSON"):
        save_model(model().replace(meta={"x": float("nan")}), p)
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["m.json"]
    with pytest.raises(ValueError, match="does not exist"):
        save_model(model(), tmp_path / "nope" / "m.json")


def write(tmp_path, obj_or_text):
    p = tmp_path / "bad.json"
    p.write_text(obj_or_text if isinstance(obj_or_text, str) else json.dumps(obj_or_text))
    return p


def _v1(d, exponents):
    d["version"] = 1
    del d["basis"]
    d["exponents"] = exponents


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.update(format="other"), "format tag"),
    (lambda d: d.update(version=3), "unsupported version"),
    (lambda d: d.update(version=True), "unsupported version"),
    (lambda d: d.pop("A"), "missing field 'A'"),
    (lambda d: d.update(A=[[1.0, 0.0], [0.0, 1.0]]), r"'A' must have shape \(3, 3\)"),
    (lambda d: d.update(E=[[1.0], [2.0], [3.0]]), r"'E' must have shape \(3, 2\)"),
    (lambda d: d.update(E=[[1.0, 2.0], [2.0, 3.0]]), r"'E' must have shape \(3, 2\)"),
    (lambda d: d.update(B=[1.0, "x", 2.0]), "'B' must be a number, got 'x'"),
    (lambda d: d.update(B=[1.0, True, 2.0]), "'B' must be a number, got True"),
    (lambda d: d.update(D="0.5"), "'D' must be a number"),
    (lambda d: d.update(D=[1.0]), "'D' must be a number"),
    (lambda d: d.update(C=[1e151, 0.0, 0.0]), "'C' has an entry of magnitude"),
    (lambda d: d.update(C=[0.0, 0.0, 0.0]), "'C' is all zero"),
    (lambda d: d.update(B=[0.0, 0.0, 0.0], E=[[0.0, 0.0]] * 3), "'B' and 'E' are all zero"),
    (lambda d: d.update(A=[[1.5, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]]), "unstable"),
    (lambda d: d.update(dt=-1.0), "dt must be"),
    (lambda d: d.update(dt="0.001"), "dt must be"),
    (lambda d: d.update(order=0), "order must be"),
    (lambda d: d.update(order=3.0), "order must be"),
    (lambda d: _v1(d, [2, 0]), "exponents must be"),
    (lambda d: _v1(d, [2, True]), "exponents must be"),
    (lambda d: d.update(basis=[{"kind": "pow", "p": 2}, {"kind": "cos", "p": 3}]),
     "'basis'.*kind must be"),
    (lambda d: d.update(basis=[{"kind": "pow", "p": 2}, {"kind": "pow", "p": "3"}]),
     "'basis'.*p must be an integer"),
    (lambda d: d.update(basis=[{"kind": "pow", "p": 2}, {"kind": "pow", "p": 2}]),
     r"duplicate basis term\(s\) \['y\^2'\]"),
    (lambda d: d.update(meta=[1]), "'meta' and 'env_overrides' must be JSON objects"),
    (lambda d: d.update(fit=3), "'fit', 'meta' and 'env_overrides' must be JSON objects"),
])
def test_mismatched_file_raises_value_error(tmp_path, mutate, match):
    d = model_to_dict(model())
    d = json.loads(json.dumps(d))
    mutate(d)
    with pytest.raises(ValueError, match=match):
        load_model(write(tmp_path, d))


def test_corrupt_files_raise_value_error(tmp_path):
    text = json.dumps(model_to_dict(table_b1_model()))
    with pytest.raises(ValueError, match="not valid JSON"):
        load_model(write(tmp_path, text[: len(text) // 2]))
    with pytest.raises(ValueError, match="non-finite"):
        load_model(write(tmp_path, text.replace("0.9992", "NaN", 1)))
    with pytest.raises(ValueError, match="non-finite"):
        load_model(write(tmp_path, text.replace("0.9992", "1e999", 1)))
    with pytest.raises(ValueError, match="JSON object"):
        load_model(write(tmp_path, "[1, 2]"))
    p = tmp_path / "bin.json"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match="UTF-8"):
        load_model(p)
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="directory"):
        load_model(tmp_path)
    if os.path.exists("/dev/zero"):
        with pytest.raises(ValueError, match="device"):
            load_model("/dev/zero")
    p = write(tmp_path, text)
    with pytest.raises(ValueError, match="limit"):
        load_model(p, max_bytes=len(text) // 2)


def test_unstable_model_needs_allow_unstable(tmp_path):
    m = model().replace(A=np.diag([1.01, 0.5, 0.2]))
    p = save_model(m, tmp_path / "u.json")
    with pytest.raises(ValueError, match=r"unstable \(spectral radius of 'A' = 1.01"):
        load_model(p)
    m2 = load_model(p, allow_unstable=True)
    np.testing.assert_array_equal(m2.A, m.A)


def test_table_b1_values_and_physics():
    m = table_b1_model()
    assert m.dt == 1 / 1000 and m.exponents == (2, 3) and m.order == 2
    assert m.A[0, 1] == 2.428e-2 and m.A[1, 0] == -2.070e-2
    assert m.B.tolist() == [-2.468e-3, 2.916e-4] and m.C.tolist() == [2.467e-3, 1.854e-2]
    assert m.D == 5.190e-7
    assert m.E.tolist() == [[1.326e2, 2.598e5], [7.221, -4.306e4]]
    assert m.is_stable()
    # its linear mode is the Duffing's (Table 3.1: fn = 3.56 Hz) within the BLA shift
    lam = np.linalg.eigvals(m.A)[0]
    fn = abs(np.log(lam)) / (2 * np.pi * m.dt)
    assert fn == pytest.approx(3.56, rel=0.01)
    # DC gain of the linear part near 1/k = 2e-3 m/N
    assert abs(m.frf([0.0])[0]) == pytest.approx(2e-3, rel=0.05)


def test_table_b2_values_and_modes():
    m = table_b2_model()
    assert m.dt == 1 / 1024 and m.exponents == (3,) and m.order == 4 and m.E.shape == (4, 1)
    assert m.A[2, 0] == -4.9715e-4 and m.A[2, 2] == 1.001 and m.A[3, 3] == 9.913e-1
    assert m.E[:, 0].tolist() == [2.245e6, 7.039e6, -2.326e6, -1.112e7]
    assert m.D == 1.318e-4 and m.is_stable()
    # SPEC 1.2: the modes fitted to this table are 3.565 Hz and 38.68 Hz
    lam = np.linalg.eigvals(m.A)
    fn = np.sort(np.abs(np.log(lam[lam.imag > 0])) / (2 * np.pi * m.dt))
    np.testing.assert_allclose(fn, [3.565, 38.68], rtol=2e-3)
