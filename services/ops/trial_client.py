"""`covfleet trial start|stop|home|state`: ask the planner's trial queryable and say what it answered."""
from __future__ import annotations

from common.errors import CovfleetError
from common.wire.keys import trial_control_key
from common.wire.messages import DecodeError, TrialReply, TrialRequest, decode, encode, encoding_of, now_ns


class NoPlannerError(CovfleetError, RuntimeError):
    """No planner answered the trial request (an operational condition: exit status 1)."""

    exit_status = 1


def request(lab, action: str, *, name: str | None = None, who: str = "", allow_missing: bool = False,
            timeout: float = 3.0) -> TrialReply:
    """Send one TrialRequest and return the planner's TrialReply (NoPlannerError when none answers)."""
    from common.bus import open_bus

    req = TrialRequest(stamp=now_ns(), action=action, name=name, who=who[:256], allow_missing=allow_missing)
    key = trial_control_key(lab.name)
    with open_bus(lab, retry_for=2.0) as bus:
        errors = []
        for reply in bus.session.get(key, payload=encode(req), encoding=encoding_of(TrialRequest), timeout=timeout):
            if reply.ok is None:
                errors.append(reply.err.payload.to_string())
                continue
            try:
                return decode(str(reply.ok.encoding), reply.ok.payload.to_bytes(), TrialReply)  # type: ignore[return-value]
            except DecodeError as exc:
                errors.append(f"bad reply: {exc}")
    if errors:
        raise NoPlannerError(f"the planner refused the request: {'; '.join(errors)}")
    raise NoPlannerError(f"no planner answered on {key} within {timeout:g} s: is the planner running "
                         "on this lab (covfleet status)?")


def describe(reply: TrialReply) -> str:
    head = f"trial {reply.trial or '-'}: {reply.state}"
    if reply.robots:
        head += f" ({', '.join(reply.robots)})"
    if reply.poses:
        head += "; start poses " + ", ".join(f"{p.robot} ({p.x:.3f}, {p.y:.3f}) m" for p in reply.poses)
    return head
