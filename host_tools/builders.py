"""Pure builders of host frames: each returns the `can.Message` to send (STYLE 6: build, then send).

Sending, waiting for the response with the same sequence number and retrying
is one small layer elsewhere (host_tools.client). Every request is E2E-protected
(ALIVE counter and CRC-8/SAE-J1850 over ID and payload, filled in by the codec);
a PARAM_REQ's sequence number is 4 bits. Values are checked against
the DBC's ranges by the codec; parameter values against the parameter table
before anything is built.
"""
from __future__ import annotations

import can

from joint_firmware import params as P
from joint_firmware import protocol
from joint_firmware.protocol import Command, ParamOp

HOST_REQ = protocol.codec("HOST_REQ")
PARAM_REQ = protocol.codec("PARAM_REQ")


class ArgumentError(ValueError):
    """A command argument refused before anything is sent (names the allowed range)."""


def _frame(codec, values: dict) -> can.Message:
    return can.Message(arbitration_id=codec.frame_id, is_extended_id=False, data=codec.encode(values))


def restamp(msg: can.Message, alive: int) -> can.Message:
    """The same request with another E2E ALIVE counter (and so another CRC): a sender counts every frame
    it sends, a retry too, since the controller drops the exact repeat of a request's previous frame."""
    codec = protocol.codec_for_id(msg.arbitration_id)
    v = codec.decode(msg.data)
    v.pop("CRC", None)  # the codec computes it
    v["ALIVE"] = alive & 0x0F
    return _frame(codec, v)


def command(cmd: Command | int, seq: int, arg_u8: int = 0, arg_f32: float = 0.0) -> can.Message:
    """A HOST_REQ; its ALIVE counter is the sequence number's low nibble (a sender that retries or keeps
    its own count restamps it)."""
    return _frame(HOST_REQ, {"CMD_ID": int(cmd), "ALIVE": seq & 0x0F, "SEQ": seq & 0xFF, "ARG_U8": int(arg_u8),
                             "ARG_F32": float(arg_f32)})


def enable(seq: int) -> can.Message:
    return command(Command.ENABLE, seq)


def disable(seq: int) -> can.Message:
    return command(Command.DISABLE, seq)


def stop(seq: int) -> can.Message:
    return command(Command.STOP, seq)


def ack(seq: int) -> can.Message:
    return command(Command.ACK, seq)


def reset_fault(seq: int) -> can.Message:
    return command(Command.RESET_FAULT, seq)


def heartbeat(seq: int, goodbye: bool = False) -> can.Message:
    """I am here (the controller supervises a host from its first heartbeat), or goodbye: stop watching me."""
    return command(Command.HEARTBEAT, seq, protocol.HEARTBEAT_GOODBYE if goodbye else 0)


def get_state(seq: int) -> can.Message:
    return command(Command.GET_STATE, seq)


def set_target(seq: int, joint: int, q_rad: float) -> can.Message:
    if not 1 <= joint <= protocol.MAX_JOINTS:
        raise ArgumentError(f"joint {joint} outside 1..{protocol.MAX_JOINTS}")
    return command(Command.SET_TARGET, seq, joint, q_rad)


def move(seq: int, duration_s: float = 0.0) -> can.Message:
    if not 0.0 <= duration_s <= 600.0:
        raise ArgumentError(f"duration {duration_s:g} s outside [0, 600] s (0: as fast as the limits allow)")
    return command(Command.MOVE, seq, 0, duration_s)


def move_frames(seq0: int, q_rad: list[float], duration_s: float = 0.0) -> list[can.Message]:
    """SET_TARGET for every joint, then MOVE: len(q_rad) + 1 frames with consecutive sequence numbers."""
    frames = [set_target(seq0 + k, k + 1, q) for k, q in enumerate(q_rad)]
    frames.append(move(seq0 + len(q_rad), duration_s))
    return frames


def set_strategy(seq: int, strategy: protocol.Strategy | int) -> can.Message:
    if not 0 <= int(strategy) <= max(protocol.Strategy):
        raise ArgumentError(f"strategy {strategy} outside 0..{max(protocol.Strategy)} "
                            f"({', '.join(s.name.lower() for s in protocol.Strategy)})")
    return command(Command.SET_STRATEGY, seq, int(strategy))


def param_read(seq: int, param: str | int, op: ParamOp = ParamOp.READ) -> can.Message:
    p = P.lookup(param)
    return _frame(PARAM_REQ, {"OP": int(op), "ALIVE": seq & 0x0F, "SEQ": seq & 0x0F, "INDEX": p.index, "VALUE": 0.0})


def param_write(seq: int, param: str | int, value: float) -> can.Message:
    p = P.lookup(param)
    reason = p.check(float(value))
    if reason:
        raise ArgumentError(reason)
    return _frame(PARAM_REQ, {"OP": int(ParamOp.WRITE), "ALIVE": seq & 0x0F, "SEQ": seq & 0x0F, "INDEX": p.index,
                              "VALUE": float(value)})
