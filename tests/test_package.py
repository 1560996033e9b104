"""The package as a user imports it: public names, import order, the README's examples."""
import re
import subprocess

import pytest

import angtri
from tests.helpers import FIXTURES, PY, ROOT


def test_public_names_load_on_first_use():
    for name in angtri.__all__:
        assert getattr(angtri, name) is not None, name
    with pytest.raises(AttributeError):
        angtri.no_such_name


@pytest.mark.parametrize("first", ["pycolmap", "angtri"])
def test_either_import_order_writes_a_report(tmp_path, first):
    """pycolmap 4.2.1's wheel and Python's zlib clash when pycolmap loads
    first; angtri never compresses, so either order writes its outputs."""
    code = (f"import {first}\nimport {'angtri' if first == 'pycolmap' else 'pycolmap'}\n"
            "from angtri.commands import retriangulate\n"
            f"retriangulate.main(model={str(FIXTURES / 'pinhole_model')!r}, output={str(tmp_path / 'o')!r})\n"
            "print('ok')\n")
    p = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "ok" in p.stdout, p.stderr[-500:]
    assert (tmp_path / "o" / "report.html").is_file()


def test_readme_python_examples_run(tmp_path):
    """Every ```python block of the README's "Python API" section runs, in
    order, with the fixtures standing in for the user's files."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Python API"):]
    section = section[:section.index("\n## ", 1)]
    code = "\n".join(re.findall(r"```python\n(.*?)```", section, re.S))
    assert code
    code = (code.replace('"sparse/0"', repr(str(FIXTURES / "pinhole_model")))
            .replace('"model_with_poses"', repr(str(FIXTURES / "multiview_fisheye" / "model")))
            .replace('"images/"', repr(str(FIXTURES / "multiview_fisheye" / "images")))
            .replace('"out"', repr(str(tmp_path / "out"))))
    p = subprocess.run([PY, "-c", code + "\nprint('ok')\n"], capture_output=True, text=True, timeout=600,
                       cwd=tmp_path)
    assert p.returncode == 0 and "ok" in p.stdout, p.stderr[-1500:]
