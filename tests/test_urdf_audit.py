"""Audit of fkcal export (URDF, MJCF) and import-urdf: inputs that once gave a wrong or unreadable file."""

from __future__ import annotations

from fkcal.cli import main

TOL = 1e-12  # m and rad


def _joint(name, kind, parent, child, xyz="0 0 0", rpy="0 0 0", axis="0 0 1", limits=(-3.0, 3.0), extra=""):
    limit = "" if kind == "fixed" else f'<limit lower="{limits[0]}" upper="{limits[1]}" effort="1" velocity="1"/>'
    ax = "" if kind == "fixed" else f'<axis xyz="{axis}"/>'
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/>{ax}{limit}{extra}</joint>')


def _urdf(joints, links):
    body = "".join(f'<link name="{ln}"/>' for ln in links) + "".join(joints)
    return f'<?xml version="1.0"?><robot name="audit">{body}</robot>'


ARM = [
    _joint("j1", "revolute", "base", "l1", "0 0 0.5"),
    _joint("j2", "revolute", "l1", "l2", "0 0 0.2", axis="0 1 0"),
    _joint("j3", "revolute", "l2", "l3", "0.3 0 0.2", axis="0 1 0"),
]
ARM_LINKS = ["base", "l1", "l2", "l3"]


def _import(tmp_path, text, tip="l3", base="base"):
    (tmp_path / "r.urdf").write_text(text)
    return main(["import-urdf", str(tmp_path / "r.urdf"), "--base", base, "--tip", tip,
                 "--out", str(tmp_path / "r.toml")])


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("fkcal: error: ") and "internal error" not in err, err
    for w in words:
        assert w in err, err
    return err


def test_a_malformed_urdf_is_refused_not_recovered(tmp_path, capsys):
    """lxml's recovering parser once dropped j2's origin and imported a wrong chain with exit 0."""
    text = _urdf(ARM, ARM_LINKS).replace('<origin xyz="0 0 0.2" rpy="0 0 0"/>',
                                         '<origin xyz="0 0 0.2" rpy="0 0 0" & />', 1)
    assert _import(tmp_path, text) == 2
    _one_line_error(capsys, "r.urdf", "not well-formed XML", "line 1")
    assert not (tmp_path / "r.toml").exists()
    truncated = _urdf(ARM, ARM_LINKS)[:-40]
    assert _import(tmp_path, truncated, tip="l2") == 2
    _one_line_error(capsys, "r.urdf", "not well-formed XML")
