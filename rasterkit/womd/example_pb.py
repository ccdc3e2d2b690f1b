"""Our own ``tf.train.Example`` protobuf classes, built at import time without protoc.

The schema mirrors ``tensorflow/core/example/{example,feature}.proto`` field by field
(same field numbers, packed repeated scalars), so the wire format is identical and
``Example.FromString(raw)`` parses real WOMD records. The messages live in their own
:class:`~google.protobuf.descriptor_pool.DescriptorPool` under the package
``rasterkit.tfexample``, so they never clash with TensorFlow's ``tensorflow.Example``
when both are loaded in the same process.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "rasterkit.tfexample"
FILE_NAME = "rasterkit/tfexample/example.proto"

_FDP = descriptor_pb2.FieldDescriptorProto


def add_field(
    msg: descriptor_pb2.DescriptorProto,
    name: str,
    number: int,
    ftype: int,
    label: int = _FDP.LABEL_OPTIONAL,
    type_name: str | None = None,
    packed: bool = False,
    oneof_index: int | None = None,
) -> None:
    """Declare field ``name`` = ``number`` of message ``msg`` in a descriptor built in code."""
    field = msg.field.add(name=name, number=number, type=ftype, label=label)
    if type_name is not None:
        field.type_name = type_name
    if packed:
        field.options.packed = True
    if oneof_index is not None:
        field.oneof_index = oneof_index


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=FILE_NAME, package=PACKAGE, syntax="proto3")
    rep = _FDP.LABEL_REPEATED

    bytes_list = fdp.message_type.add(name="BytesList")
    add_field(bytes_list, "value", 1, _FDP.TYPE_BYTES, rep)

    float_list = fdp.message_type.add(name="FloatList")
    add_field(float_list, "value", 1, _FDP.TYPE_FLOAT, rep, packed=True)

    int64_list = fdp.message_type.add(name="Int64List")
    add_field(int64_list, "value", 1, _FDP.TYPE_INT64, rep, packed=True)

    feature = fdp.message_type.add(name="Feature")
    feature.oneof_decl.add(name="kind")
    add_field(feature, "bytes_list", 1, _FDP.TYPE_MESSAGE, type_name=f".{PACKAGE}.BytesList",
           oneof_index=0)  # fmt: skip
    add_field(feature, "float_list", 2, _FDP.TYPE_MESSAGE, type_name=f".{PACKAGE}.FloatList",
           oneof_index=0)  # fmt: skip
    add_field(feature, "int64_list", 3, _FDP.TYPE_MESSAGE, type_name=f".{PACKAGE}.Int64List",
           oneof_index=0)  # fmt: skip

    features = fdp.message_type.add(name="Features")
    entry = features.nested_type.add(name="FeatureEntry")
    entry.options.map_entry = True
    add_field(entry, "key", 1, _FDP.TYPE_STRING)
    add_field(entry, "value", 2, _FDP.TYPE_MESSAGE, type_name=f".{PACKAGE}.Feature")
    add_field(features, "feature", 1, _FDP.TYPE_MESSAGE, rep,
           type_name=f".{PACKAGE}.Features.FeatureEntry")  # fmt: skip

    example = fdp.message_type.add(name="Example")
    add_field(example, "features", 1, _FDP.TYPE_MESSAGE, type_name=f".{PACKAGE}.Features")
    return fdp


def message_class(descriptor):  # type: ignore[no-untyped-def]
    """The message class of ``descriptor`` (across protobuf versions)."""
    get = getattr(message_factory, "GetMessageClass", None)
    if get is not None:  # protobuf >= 4.21
        return get(descriptor)
    return message_factory.MessageFactory(descriptor.file.pool).GetPrototype(descriptor)


POOL = descriptor_pool.DescriptorPool()
FILE_DESCRIPTOR = POOL.Add(_file_descriptor())

BytesList = message_class(POOL.FindMessageTypeByName(f"{PACKAGE}.BytesList"))
FloatList = message_class(POOL.FindMessageTypeByName(f"{PACKAGE}.FloatList"))
Int64List = message_class(POOL.FindMessageTypeByName(f"{PACKAGE}.Int64List"))
Feature = message_class(POOL.FindMessageTypeByName(f"{PACKAGE}.Feature"))
Features = message_class(POOL.FindMessageTypeByName(f"{PACKAGE}.Features"))
Example = message_class(POOL.FindMessageTypeByName(f"{PACKAGE}.Example"))

__all__ = ["BytesList", "Example", "Feature", "Features", "FloatList", "Int64List"]
