"""Parameter TOML files: round trip, validation messages, the shipped nominal file."""

from __future__ import annotations

import dataclasses
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cubli_sysid import edge as models
from cubli_sysid.edge.params import NOMINAL, EdgeParams
from cubli_sysid.errors import CubliError
from cubli_sysid.io.params import load_nominal, nominal_params_path, read_params, write_params

#: The brief's table (section 2), typed in again here on purpose. Theta is the sum the
#: brief gives for it, 3.34e-3 + m_w l_w^2 + Theta_w = 5.38e-3 (its table prints 6.38e-3,
#: which contradicts both that sum and its unstable pole near 10 rad/s).
THETA_SUM = 3.34e-3 + 0.204 * 0.085**2 + 0.57e-3
BRIEF_TABLE = {
    "K_m": 25.1e-3,
    "C_w": 0.05e-3,
    "Theta_w": 0.57e-3,
    "Theta": 5.38e-3,
    "m_h": 0.419,
    "m_w": 0.204,
    "l_h": 0.075,
    "l_w": 0.085,
    "i_max": 5.0,
}


# --------------------------------------------------------------------------- shipped file


def test_shipped_nominal_equals_brief_table():
    p = load_nominal()
    for name, value in BRIEF_TABLE.items():
        assert getattr(p, name) == value, name
    assert p.g0 == 9.81
    assert p.C_c == 0.0 and p.tau == 0.0
    assert p == NOMINAL == EdgeParams()
    assert p.Theta == pytest.approx(THETA_SUM, rel=1e-3)  # the brief's own sum, 3 digits
    assert np.sqrt(p.mgl / p.Theta_hat) == pytest.approx(10.0, rel=0.01)  # "near 10 rad/s"


def test_shipped_nominal_file_documents_sources():
    path = nominal_params_path()
    assert path.is_file()
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    assert doc["schema"] == "cubli-sysid/edge-params"
    assert set(doc["parameters"]) == set(models.PARAM_INFO)
    for name in BRIEF_TABLE:
        assert doc["sources"][name].strip(), name


def test_param_info_covers_every_field():
    names = [f.name for f in dataclasses.fields(EdgeParams)]
    assert list(models.PARAM_INFO) == names
    assert set(models.FIT_PARAMETERS) <= set(names)
    assert all(models.PARAM_INFO[n].unit for n in names)


# --------------------------------------------------------------------------- round trip

positive = st.floats(min_value=1e-9, max_value=1e6, allow_nan=False, allow_infinity=False)
nonneg = st.one_of(st.just(0.0), positive)


@st.composite
def param_sets(draw):
    Theta_w = draw(positive)
    Theta = Theta_w * draw(st.floats(min_value=1.0 + 1e-9, max_value=1e3))
    if not Theta > Theta_w:
        Theta = Theta_w * 2.0
    return EdgeParams(
        K_m=draw(positive), C_w=draw(nonneg), Theta=Theta, Theta_w=Theta_w, m_h=draw(positive),
        m_w=draw(positive), l_h=draw(positive), l_w=draw(positive), g0=draw(positive),
        i_max=draw(positive), C_c=draw(nonneg), tau=draw(nonneg),
    )


@settings(max_examples=100, deadline=None)
@given(p=param_sets(), description=st.text(max_size=40), source=st.text(max_size=40),
       key=st.text(min_size=1, max_size=10).filter(lambda k: k != "K_m"))
def test_format_and_parse_round_trip_exactly(p, description, source, key):
    text = models.format_params(p, description=description,
                                sources={"K_m": source, key: "x"})
    doc = tomllib.loads(text)
    assert doc["sources"][key] == "x"
    assert models.params_from_mapping(doc) == p
    if description:
        assert doc["description"] == " ".join(description.split())
    assert doc["sources"]["K_m"] == " ".join(source.split())


def test_write_read_round_trip_and_force(tmp_path):
    p = NOMINAL.replace(K_m=0.0312345678901234, C_c=1.5e-3, tau=0.0123, Theta=7.1e-3)
    path = tmp_path / "p.toml"
    out = write_params(path, p, description='fitted "edge" A\\B',
                              sources={"K_m": "fit of run 3"})
    assert out == path
    assert read_params(path) == p
    before = path.read_bytes()
    with pytest.raises(CubliError, match="exists"):
        write_params(path, NOMINAL)
    assert path.read_bytes() == before  # untouched
    write_params(path, NOMINAL, force=True)
    assert read_params(path) == NOMINAL
    assert sorted(x.name for x in tmp_path.iterdir()) == ["p.toml"]  # no temp files left


def test_partial_file_takes_nominal_for_missing_values(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("[parameters]\nK_m = 0.03\ntau = 0\n", encoding="utf-8")
    assert read_params(path) == NOMINAL.replace(K_m=0.03)


# --------------------------------------------------------------------------- bad files

BAD_FILES = [
    ("[parameters]\nK_m = 0.03\nK_x = 1.0\n", ["unknown parameter", "K_x"]),
    ("[parameters]\nK_m = 0.0\n", ["K_m", "> 0"]),
    ("[parameters]\nl_h = -0.075\n", ["l_h", "> 0"]),
    ("[parameters]\ntau = -0.001\n", ["tau", ">= 0"]),
    ('[parameters]\nTheta = "6.38e-3"\n', ["Theta", "number"]),
    ("[parameters]\nC_w = true\n", ["C_w", "number"]),
    ("[parameters]\nm_h = [0.4]\n", ["m_h", "number"]),
    ("[parameters]\ng0 = nan\n", ["g0", "finite"]),
    ("[parameters]\ng0 = inf\n", ["g0", "finite"]),
    ("schema = \"cubli-sysid/edge-params\"\nK_m = 0.03\n", ["K_m", "[parameters]"]),
    ("", ["is empty"]),
    ("parameters = 3\n", ["missing [parameters]"]),
    ("[parameters\nK_m = 0.03\n", ["not a valid TOML"]),
    ("[parameters]\nK_m = 0.03\nK_m = 0.04\n", ["not a valid TOML"]),
    ("[parameters]\nTheta = 0.5e-3\nTheta_w = 0.57e-3\n", ["Theta", "Theta_w", "exceed"]),
    ("[parameters]\nTheta = 0.57e-3\nTheta_w = 0.57e-3\n", ["Theta", "exceed"]),
    ("[parameter]\nK_m = 0.03\n", ["unknown top-level", "parameter"]),
    ('schema = "something/else"\n[parameters]\nK_m = 0.03\n', ["schema", "something/else"]),
]


@pytest.mark.parametrize(("content", "words"), BAD_FILES)
def test_bad_parameter_files_rejected_with_clear_message(tmp_path, content, words):
    path = tmp_path / "bad-params.toml"
    path.write_text(content, encoding="utf-8")
    with pytest.raises(CubliError) as info:
        read_params(path)
    msg = str(info.value)
    assert "bad-params.toml" in msg
    assert "\n" not in msg.strip() or "not a valid TOML" in msg
    for w in words:
        assert w in msg, (w, msg)


def test_missing_and_undecodable_parameter_files(tmp_path):
    with pytest.raises(CubliError, match="not found"):
        read_params(tmp_path / "nope.toml")
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b"[parameters]\n# \xe9\xff\nK_m = 0.03\n")
    with pytest.raises(CubliError, match="latin1.toml"):
        read_params(bad)
