"""One ``sys.unraisablehook`` for the two things an exception that cannot propagate (raised in a
gc callback, a ``__del__`` or a library's late callback) must not do here:

* :func:`quiet_event_loop_noise` -- drop asyncio's ``RuntimeError: Event loop is closed``, which
  tensorstore's late callbacks raise by the dozen after an orbax read failed (during the
  failure and again at interpreter exit): noise after an error that is already reported;
* :func:`redeliver_interrupts` -- a Ctrl-C that lands in a gc callback (JAX registers one) is
  "ignored" by Python and the run would go on; it is raised again in the main thread instead.

Everything else reaches the hook that was installed before. One function serves both (and is
re-installed if someone replaced it), so these never wrap each other into a loop.
"""

from __future__ import annotations

import _thread
import sys
import threading

_ENABLED = {"quiet_loop": False, "redeliver": False}
_PREVIOUS = [sys.__unraisablehook__]


def _hook(unraisable) -> None:
    exc = unraisable.exc_value
    if _ENABLED["redeliver"] and isinstance(exc, KeyboardInterrupt):
        # as if Ctrl-C arrived again, once the main thread has left this hook (raised here, it
        # would be dropped too); should it land in a callback again, this repeats
        threading.Timer(0.05, _thread.interrupt_main).start()
        return
    if (_ENABLED["quiet_loop"] and isinstance(exc, RuntimeError)
            and str(exc) == "Event loop is closed"):
        return
    _PREVIOUS[0](unraisable)


def _install() -> None:
    if sys.unraisablehook is not _hook:
        _PREVIOUS[0] = sys.unraisablehook
        sys.unraisablehook = _hook


def quiet_event_loop_noise() -> None:
    _ENABLED["quiet_loop"] = True
    _install()


def redeliver_interrupts() -> None:
    _ENABLED["redeliver"] = True
    _install()
