"""Tests of the JSON Schemas in schemas/ and their agreement with datakit.schema and the factories."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from referencing import Registry, Resource

from datakit.ingest.schemacheck import check_measurement
from datakit.ingest.targets import compute_targets
from datakit.schema import (
    BRANCHES,
    CAMERAS,
    DATASET_SCHEMA_VERSION,
    DATASET_SCHEMA_VERSIONS,
    LIGHT_STATES,
    NUM_LEAD_CLASSES,
    RAW_SCHEMA_VERSION,
    RAW_SCHEMA_VERSIONS,
    ROAD_OPTION,
    F,
    T,
    load_json_schema,
    parse_sample_key,
    sample_key,
)
from tests.datakit.factories import make_measurement, write_native_episode

NAMES = ("episode", "measurement", "sample")


@pytest.mark.parametrize("name", NAMES)
def test_schema_is_valid_draft_2020_12_with_id_and_version(name):
    schema = load_json_schema(name)
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["$id"] == f"https://datakit.dev/schemas/1.2/{name}.schema.json"
    version = DATASET_SCHEMA_VERSION if name == "sample" else RAW_SCHEMA_VERSION
    readable = DATASET_SCHEMA_VERSIONS if name == "sample" else RAW_SCHEMA_VERSIONS
    assert version == "1.2"
    assert schema["properties"]["schema_version"]["enum"] == list(readable) == ["1.0", "1.1", "1.2"]


def test_measurement_fields_match_schema_constants():
    schema = load_json_schema("measurement")
    assert tuple(schema["required"]) == F.REQUIRED
    assert set(schema["properties"]) == {*F.REQUIRED, *F.OPTIONAL, *F.PROVENANCE, "schema_version"}
    assert schema["properties"][F.COMMAND]["enum"] == sorted(ROAD_OPTION.values())
    assert tuple(schema["properties"][F.TRAFFIC_LIGHT]["properties"]["state"]["enum"]) == LIGHT_STATES
    control = schema["properties"][F.CONTROL]["properties"]
    assert (control["steer"]["minimum"], control["steer"]["maximum"]) == (-1, 1)
    assert (control["throttle"]["minimum"], control["throttle"]["maximum"]) == (0, 1)
    assert (control["brake"]["minimum"], control["brake"]["maximum"]) == (0, 1)
    speed = schema["properties"][F.SPEED]                     # 1.1: signed, negative while reversing
    assert "minimum" not in speed and "negative while reversing" in speed["description"]
    assert schema["properties"][F.TARGET_SPEED]["minimum"] == 0
    assert schema["properties"][F.TARGET_POINT] == {**schema["properties"][F.LOCATION],
                                                    "description": schema["properties"][F.TARGET_POINT]["description"]}


def test_every_field_documents_its_unit_or_meaning():
    def walk(node, path):
        for key, sub in node.get("properties", {}).items():
            assert sub.get("description"), f"{path}.{key} has no description"
            walk(sub, f"{path}.{key}")
    for name in NAMES:
        walk(load_json_schema(name), name)


def test_episode_required_fields_match_the_doc():
    schema = load_json_schema("episode")
    assert set(schema["required"]) == {"schema_version", "episode_id", "town", "weather", "cameras", "collector"}
    assert schema["anyOf"] == [{"required": ["dt"]}, {"required": ["fps"]}]
    doc = (Path(__file__).resolve().parents[2] / "docs" / "raw-log-format.md").read_text()
    for field in (*schema["properties"], *load_json_schema("measurement")["properties"]):
        assert f"`{field}`" in doc, f"{field} is not documented in docs/raw-log-format.md"


def test_sample_targets_match_schema_constants():
    targets = load_json_schema("sample")["properties"]["targets"]
    names = {v for k, v in vars(T).items() if k.isupper()}
    assert set(targets["properties"]) == names
    assert targets["properties"][T.BRANCH]["maximum"] == len(BRANCHES) - 1
    assert targets["properties"][T.LEAD_CLASS]["maximum"] == NUM_LEAD_CLASSES - 1


def test_factory_output_validates(tmp_path):
    folder = write_native_episode(tmp_path, "ep_0001", frames=5, size=16)
    jsonschema.validate(json.loads((folder / "episode.json").read_text()), load_json_schema("episode"))
    measurement = load_json_schema("measurement")
    for path in sorted((folder / "measurements").iterdir()):
        jsonschema.validate(json.loads(path.read_text()), measurement)
    lean = write_native_episode(tmp_path, "ep_0002", frames=2, size=16, optional=False, cameras=CAMERAS[:1])
    jsonschema.validate(json.loads((lean / "measurements/000001.json").read_text()), measurement)


def test_schema_rejects_what_validation_rejects():
    measurement = load_json_schema("measurement")
    record = make_measurement(0, np.random.default_rng(0))
    for bad in ({**record, F.COMMAND: 0}, {**record, F.TARGET_SPEED: -1.0}, {**record, F.FRAME: 10**8},
                {**record, F.CONTROL: {"steer": 2.0, "throttle": 0.0, "brake": 0.0}},
                {k: v for k, v in record.items() if k != F.TIMESTAMP}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, measurement)
        assert check_measurement(bad), bad  # the compiled checker ingest runs rejects it too


def test_a_sample_built_from_factory_data_validates():
    measurement, sample = load_json_schema("measurement"), load_json_schema("sample")
    registry = Registry().with_resource(measurement["$id"], Resource.from_contents(measurement))
    rng = np.random.default_rng(0)
    records = [make_measurement(i, rng) for i in range(30)]
    targets = compute_targets(records, dt=0.1, geo_reference={"lat": 49.0, "lon": 8.0, "alt": 0.0})
    validator = jsonschema.Draft202012Validator(sample, registry=registry)
    for record, target in zip(records, targets):
        key = sample_key("ep_0001", record[F.FRAME])
        doc = {"schema_version": DATASET_SCHEMA_VERSION, "key": key, "episode": "ep_0001",
               "frame": record[F.FRAME], "measurement": record, "targets": target}
        validator.validate(json.loads(json.dumps(doc)))
        assert parse_sample_key(key) == ("ep_0001", record[F.FRAME])
    broken = {"schema_version": "1.0", "key": "ep.1_000000", "episode": "ep_0001", "frame": 0,
              "measurement": {**records[0], F.COMMAND: 9}, "targets": targets[0]}
    errors = {e.json_path for e in validator.iter_errors(broken)}
    assert errors == {"$.key", "$.measurement.command"}
