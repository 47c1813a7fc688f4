"""``/v1/chat/completions`` and ``/v1/models`` with the official ``openai`` client against the
real server (uvicorn on loopback), streaming and not, and the error bodies it gets."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import httpx
import openai
import pytest
from servicekit import KITTI_K, LiveServer, SlowGrounder, serve, tiny_settings

KEY = "sk-test-key-0001"


@pytest.fixture(scope="module")
def spy(tiny_grounder) -> SlowGrounder:
    return SlowGrounder(tiny_grounder)  # records what the model was asked


@pytest.fixture(scope="module")
def server(spy) -> Iterator[LiveServer]:
    with serve(tiny_settings(api_keys=[KEY], chat_max_new_tokens=8), grounder=spy) as live:
        yield live


@pytest.fixture
def client(server) -> Iterator[openai.OpenAI]:
    with openai.OpenAI(base_url=server.url + "/v1", api_key=KEY, max_retries=0) as c:
        yield c


def _messages(image_url: str, text: str = "how far is the car?") -> list[dict[str, Any]]:
    return [
        {"role": "system", "content": "You locate objects in 3D."},
        {
            "role": "user",
            "content": [
                {"type": "text", "text": text},
                {"type": "image_url", "image_url": {"url": image_url}},
            ],
        },
    ]


def _boxes(content: str) -> dict[str, Any]:
    """The JSON object that ends the assistant message."""
    return json.loads(content[content.index('{"detections"') :])


def test_models_lists_the_served_model(client):
    (model,) = client.models.list().data
    assert model.id == "llmi3d-tiny" and model.object == "model"


def test_completion_returns_the_box_as_json_and_in_the_extension(client, kitti_url):
    completion = client.chat.completions.create(
        model="llmi3d-tiny",
        messages=_messages(kitti_url),
        extra_body={"llmi3d": {"camera": KITTI_K, "include": ["corners_3d"]}},
    )
    message = completion.choices[0].message
    assert message.role == "assistant" and completion.choices[0].finish_reason == "stop"
    extension = completion.model_extra["llmi3d"]
    assert extension["camera"]["source"] == "provided"
    assert extension["camera"]["fx"] == pytest.approx(KITTI_K["fx"])
    detections = _boxes(message.content)["detections"]
    assert len(detections) == len(extension["detections"]) == 1  # the VQA answer's box
    assert detections[0]["box_3d"] == extension["detections"][0]["box_3d"]
    assert len(detections[0]["corners_3d"]) == 8
    answer = extension["answer"]
    assert message.content.startswith(answer) if answer else True


def test_no_camera_falls_back_to_the_default_fov(client, kitti_url):
    completion = client.chat.completions.create(
        model="llmi3d-tiny",
        messages=_messages(kitti_url, "the car"),
        extra_body={"llmi3d": {"task": "ground"}},
    )
    extension = completion.model_extra["llmi3d"]
    assert extension["camera"]["source"] == "default_fov" and extension["answer"] is None
    assert _boxes(completion.choices[0].message.content)["detections"][0]["label"] == "the car"


def test_streaming_sends_deltas_then_the_box(client, kitti_url):
    stream = client.chat.completions.create(
        model="llmi3d-tiny",
        messages=_messages(kitti_url),
        stream=True,
        extra_body={"llmi3d": {"camera": {"fov_deg": 70}}},
    )
    chunks = list(stream)
    assert chunks[0].choices[0].delta.role == "assistant"
    text = "".join(c.choices[0].delta.content or "" for c in chunks)
    last = chunks[-1]
    assert last.choices[0].finish_reason == "stop"
    extension = last.model_extra["llmi3d"]
    assert _boxes(text)["detections"][0]["box_3d"] == extension["detections"][0]["box_3d"]
    answer = extension["answer"] or ""
    assert text.startswith(answer)
    assert all(c.id == chunks[0].id for c in chunks)


@pytest.mark.parametrize("stream", [False, True])
def test_earlier_turns_are_the_conversation_and_any_user_turn_has_the_image(
    client, spy, kitti_url, stream
):
    """system / user (image) / assistant / user: the last user text is the question, the
    first turn and the assistant's answer (its boxes' JSON dropped) are the history, the
    image comes from the first user turn; the system message is not read."""
    first = client.chat.completions.create(model="llmi3d-tiny", messages=_messages(kitti_url))
    reply = first.choices[0].message.content
    answer = first.model_extra["llmi3d"]["answer"]
    conversation = [
        *_messages(kitti_url, "how far is the car?"),
        {"role": "assistant", "content": reply},
        {"role": "user", "content": "and how wide is it?"},
    ]
    asked = len(spy.prepared)
    completion = client.chat.completions.create(
        model="llmi3d-tiny", messages=conversation, stream=stream
    )
    if stream:
        last = list(completion)[-1]
        assert last.choices[0].finish_reason == "stop"
        extension = last.model_extra["llmi3d"]
    else:
        extension = completion.model_extra["llmi3d"]
    assert extension["image"] == {"width": 1242, "height": 375}  # the first turn's image
    (item,) = spy.prepared[asked:]
    assert item.text == "and how wide is it?"
    assert item.history == (("how far is the car?", answer),)
    assert item.image.shape == (375, 1242, 3)


def test_a_conversation_that_ends_with_the_assistant_is_refused(client, kitti_url):
    messages = [*_messages(kitti_url), {"role": "assistant", "content": "12 m"}]
    with pytest.raises(openai.BadRequestError) as info:
        client.chat.completions.create(model="llmi3d-tiny", messages=messages)
    assert "last message" in info.value.body["message"]


def test_wrong_key_is_an_openai_401(server, kitti_url):
    with (
        openai.OpenAI(base_url=server.url + "/v1", api_key="nope", max_retries=0) as bad,
        pytest.raises(openai.AuthenticationError) as info,
    ):
        bad.chat.completions.create(model="llmi3d-tiny", messages=_messages(kitti_url))
    assert info.value.status_code == 401
    assert info.value.body["type"] == "authentication_error"


@pytest.mark.parametrize(
    ("messages", "extension", "status"),
    [
        ([{"role": "user", "content": "no image"}], {}, 400),
        (None, {"camera": {"fov_deg": 1e-322}}, 422),
        (None, {"box_2d": [10, 10, 5, 5]}, 422),
        (None, {"point_2d": [0, False]}, 422),
        (_messages("data:image/png;base64,AAAA"), {}, 400),
    ],
)
def test_bad_requests_get_openai_error_bodies(client, kitti_url, messages, extension, status):
    with pytest.raises(openai.APIStatusError) as info:
        client.chat.completions.create(
            model="llmi3d-tiny",
            messages=messages or _messages(kitti_url),
            extra_body={"llmi3d": extension},
        )
    assert info.value.status_code == status
    assert set(info.value.body) >= {"message", "type", "code"}


def test_streamed_refusal_is_an_http_error_too(server, kitti_url):
    body = {"messages": _messages("data:image/png;base64,AAAA"), "stream": True}
    r = httpx.post(
        server.url + "/v1/chat/completions",
        json=body,
        headers={"Authorization": f"Bearer {KEY}"},
        timeout=30,
    )
    assert r.status_code == 400 and r.json()["error"]["type"] == "invalid_request_error"


def test_body_over_the_limit_is_an_openai_413(make_app):
    from servicekit import asgi_client

    async def post() -> httpx.Response:
        async with asgi_client(make_app(max_image_bytes=1024)) as client:
            return await client.post(
                "/v1/chat/completions",
                content=b"{" + b" " * 200_000 + b"}",
                headers={"content-type": "application/json"},
            )

    import asyncio

    r = asyncio.run(post())
    assert r.status_code == 413
    assert r.json()["error"]["type"] == "invalid_request_error"
