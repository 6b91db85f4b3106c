"""The upload's query model is generated from the encode-options table: the CLI's flags,
sent as query parameters, arrive as the same options; the OpenAPI schema documents every
option and every error answer from the status table."""

from __future__ import annotations

import argparse

import pytest
from pydantic import ValidationError

from wavetex.encoder.options import (
    ENCODE_OPTIONS,
    add_encode_arguments,
    option_values,
    query_params,
)
from wavetex.server.app import create_app
from wavetex.server.errors import ANSWERS, error_responses
from wavetex.server.options import (
    EncodeQuery,
    EncodeRequest,
    encode_query_schema,
    request_from_query,
)
from wavetex.server.settings import Settings

ARGVS = [
    [],
    ["--lossless", "--channels-last", "--shape", "4x5x2", "--dtype", "uint8"],
    ["--target-ratio", "6", "--quant", "u8", "--base-levels", "3", "--max-width", "4096"],
    ["--target-ratio", "6", "--quant", "u8", "--fine-levels", "1"],
    ["--threshold", "0.5", "--nonfinite", "0", "--kind", "volume", "--material", "gold"],
]


@pytest.mark.parametrize("argv", ARGVS)
def test_flags_sent_as_a_query_arrive_as_the_same_options(argv):
    p = argparse.ArgumentParser()
    add_encode_arguments(p)
    args = p.parse_args(argv)
    reader, options = option_values(args)
    arrived = request_from_query(EncodeQuery.model_validate(query_params(args)))
    assert arrived == EncodeRequest(**reader, **options)
    assert EncodeRequest.from_json(arrived.to_json()) == arrived


def test_request_fields_are_the_table():
    assert [f for f in EncodeRequest.__dataclass_fields__] == [s.name for s in ENCODE_OPTIONS]
    assert set(EncodeQuery.model_fields) == {s.name for s in ENCODE_OPTIONS}


@pytest.mark.parametrize(
    "query",
    [
        {"lossless": "true", "target_ratio": "4"},
        {"threshold": "1", "target_psnr": "30"},
        {"quant": "u4"},
        {"kind": "movie"},
        {"max_width": "0"},
        {"base_levels": "many"},
        {"shape": "x" * 65},
    ],
)
def test_the_query_model_states_the_constraints(query):
    with pytest.raises(ValidationError):
        EncodeQuery.model_validate(query)


def test_openapi_documents_each_option_and_error_from_the_tables(tmp_path):
    import wavetex

    schema = create_app(Settings(data_dir=tmp_path)).openapi()
    assert schema["info"]["version"] == wavetex.__version__
    upload = schema["paths"]["/v1/datasets"]["post"]
    params = {p["name"]: p for p in upload["parameters"] if p["in"] == "query"}
    # the options: one exploded form object (its rules between options), no parameter each
    assert sorted(params) == ["filename", "options"]
    options = params["options"]
    assert (options["style"], options["explode"]) == ("form", True)
    assert options["schema"] == encode_query_schema()
    for spec in ENCODE_OPTIONS:
        assert options["schema"]["properties"][spec.name]["description"] == spec.help, spec.name
    body = upload["requestBody"]
    assert body["required"] and body["content"]["application/octet-stream"]["schema"] == {
        "type": "string",
        "format": "binary",
        "minLength": 1,
    }
    assert body["content"]["multipart/form-data"]["schema"]["required"] == ["file"]
    # the write routes state their bearer token (and nothing else does)
    assert schema["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    secured = sorted(
        f"{m} {p}" for p, ms in schema["paths"].items() for m, op in ms.items() if "security" in op
    )
    assert secured == ["delete /v1/datasets/{dataset_id}", "post /v1/datasets"]
    for code, text in ((404, "no such dataset"), (413, "exceeds"), (416, "outside")):
        assert text in next(t for _, c, t in ANSWERS if c == code)
    described = error_responses(401, 413, 507)
    assert set(described) == {401, 413, 422, 507}
    for code in (413, 507):
        assert upload["responses"][str(code)]["description"] == described[code]["description"]
    with pytest.raises(KeyError):
        error_responses(418)
