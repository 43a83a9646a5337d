"""How an episode MCAP stores biact messages, and how every reader gets them back (inspect, the training
dataset, the LeRobot export, replay).

Two kinds of record channel carry biact messages; everything else in a file is a derived view:

* `msgpack`: the bytes as received (state blocks, chunks, commands, events, clock, world; camera frames in
  recordings made before frames were stored once, or with `camera_storage = "msgpack"`). Channel metadata
  `schema` names the biact schema.
* `protobuf` on the camera's own key (`biact/<rig>/camera/<name>`) with channel metadata `schema` =
  `biact.CameraFrame`: each frame stored ONCE as `foxglove.CompressedImage`, so Foxglove shows it and our
  readers rebuild the same CameraFrame from it. What the CompressedImage lacks travels in the channel metadata
  (rig, camera, encoding, width, height: constant per channel; a size change opens a new channel) and in the
  MCAP record (sequence = seq mod 2**32, publish_time = t_ns).

Views (`foxglove/<rig>/...`: joint samples, logs, and the old second copy of each image) return None.
"""

from __future__ import annotations

from typing import Any

from common.errors import MessageError
from common.foxglove_wire import (
    COMPRESSED_IMAGE_SCHEMA,
    compressed_image,
    compressed_image_parts,
    parse_compressed_image,
)
from common.messages import CameraFrame, check, decode

FRAME_CHANNEL_ENCODING = "protobuf"
FRAME_SCHEMA = COMPRESSED_IMAGE_SCHEMA
STORED_ONCE = ("jpeg", "png")  # encodings a CompressedImage carries; raw_rgb8 stays msgpack


def frame_channel_metadata(frame: CameraFrame) -> dict[str, str]:
    """Channel metadata of a stored-once camera channel (everything a CompressedImage does not carry)."""
    return {
        "schema": CameraFrame.SCHEMA,
        "v": str(CameraFrame.VERSION),
        "rig": frame.rig,
        "camera": frame.camera,
        "encoding": frame.encoding,
        "width": str(frame.width),
        "height": str(frame.height),
    }


def frame_record(frame: CameraFrame) -> bytes:
    """The stored-once record of a JPEG/PNG frame: a foxglove.CompressedImage, frame_id = camera name."""
    return compressed_image(frame.t_ns, frame.camera, frame.data, frame.encoding)


def frame_record_parts(frame: CameraFrame) -> tuple[bytes, bytes | memoryview, bytes]:
    """frame_record(frame) as three parts back to back (framing, image, framing), for a writer that copies
    the image once into its chunk instead of joining it first."""
    return compressed_image_parts(frame.t_ns, frame.camera, frame.data, frame.encoding)


def is_record_channel(channel: Any) -> bool:
    """Whether a channel carries biact messages (as opposed to a derived Foxglove view)."""
    if channel.message_encoding == "msgpack":
        return True
    return channel.message_encoding == FRAME_CHANNEL_ENCODING and channel.metadata.get("schema") == (
        CameraFrame.SCHEMA
    )


def record_schema(channel: Any) -> str | None:
    """The biact schema a record channel carries, or None for views and channels of other tools."""
    return channel.metadata.get("schema") if is_record_channel(channel) else None


def frame_from_record(channel: Any, message: Any) -> CameraFrame:
    """Rebuild the CameraFrame of a stored-once record. MessageError (naming the field) if anything is off."""
    md = channel.metadata
    try:
        img = parse_compressed_image(message.data)
    except ValueError as exc:
        raise MessageError("data", f"not a foxglove.CompressedImage: {exc}") from None
    fields: dict[str, Any] = {}
    for name in ("width", "height"):
        try:
            fields[name] = int(md[name])
        except KeyError:
            raise MessageError(f"channel metadata {name}", "missing") from None
        except ValueError:
            raise MessageError(f"channel metadata {name}", f"{md[name]!r} is not an int") from None
    for name in ("rig", "camera", "encoding"):
        if name not in md:
            raise MessageError(f"channel metadata {name}", "missing")
    if img["format"] != md["encoding"]:
        raise MessageError("format", f"{img['format']!r} but the channel says {md['encoding']!r}")
    frame = CameraFrame(
        seq=int(message.sequence),
        t_ns=int(img["timestamp_ns"]),
        rig=md["rig"],
        camera=md["camera"],
        encoding=md["encoding"],
        width=fields["width"],
        height=fields["height"],
        data=img["data"],  # type: ignore[arg-type]
    )
    return check(frame)


def recorded_message(channel: Any, message: Any) -> Any | None:
    """The biact message of one MCAP record, or None for a view. Raises MessageError for a broken record."""
    if channel.message_encoding == "msgpack":
        return decode(message.data)
    if is_record_channel(channel):
        return frame_from_record(channel, message)
    return None


__all__ = [
    "FRAME_CHANNEL_ENCODING",
    "FRAME_SCHEMA",
    "STORED_ONCE",
    "frame_channel_metadata",
    "frame_from_record",
    "frame_record",
    "frame_record_parts",
    "is_record_channel",
    "record_schema",
    "recorded_message",
]
