"""The master reads an FMU file's model description once per version of the file and process."""
import os
import shutil

import pytest

from orchestrator.cosim import master

pytestmark = pytest.mark.integration


def test_a_model_description_is_read_once_and_again_for_a_new_file(built_fmus, tmp_path, monkeypatch):
    reads = []
    original = master.read_model_description
    monkeypatch.setattr(master, "read_model_description", lambda p: reads.append(p) or original(p))
    fmu = tmp_path / "X.fmu"
    shutil.copy(built_fmus["Robot"], fmu)
    first = master._model_description(fmu.resolve())
    assert master._model_description(fmu.resolve()) is first and len(reads) == 1
    assert first.coSimulation.modelIdentifier == "Robot"
    partial = tmp_path / "X.partial"
    shutil.copy(built_fmus["Obstacle"], partial)
    os.replace(partial, fmu)  # a rebuild: another file at the same path
    second = master._model_description(fmu.resolve())
    assert len(reads) == 2 and second.coSimulation.modelIdentifier == "Obstacle"
    assert sum(k[0] == str(fmu.resolve()) for k in master._model_cache) == 1  # the old version dropped
