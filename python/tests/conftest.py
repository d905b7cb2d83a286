import pytest

import metahrl
from metahrl import _native


@pytest.fixture(scope="session")
def skill_files(tmp_path_factory):
    """Four seeded skill policy files (+x, -x, +y, -y), written by the Rust policy-file code."""
    d = tmp_path_factory.mktemp("skills")
    paths = []
    for k in range(metahrl.N_SKILLS):
        p = d / f"skill{k}.safetensors"
        _native._write_test_skill(str(p), 100 + k)
        paths.append(str(p))
    return paths
