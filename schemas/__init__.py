"""The message contract of colonypick: pydantic v2 models for every endpoint, and the keys.

Every service imports its requests and replies from here and nowhere else, so the processes meet on
one definition. Units are SI (metres, radians, seconds, microlitres); millimetres and degrees appear
only in reports.
"""

from colonypick.schemas.common import SCHEMA_VERSION, ErrorCode, ErrorReply, Message

__all__ = ["SCHEMA_VERSION", "ErrorCode", "ErrorReply", "Message"]
