"""Serialized messages handed to rcl and taken from it without rclpy's own copies (ctypes on librcl).

rclpy's raw path copies each message once more than the middleware does: ``publish(bytes)``
copies the bytes into a C++ string before rcl sees them, and a raw take copies the middleware's
sample into a fresh rcl buffer and that again into a new Python ``bytes``. For a 4 MB frame each
copy is about 0.7 ms of CPU on the 2-core machine, paid by every publisher and by every
subscriber of every frame (a locator receives the frames of the other shards too).

`publish_serialized` passes rcl a view on the caller's buffer (bytes, memoryview, a mapped
file); `SerializedTaker` takes into rcl buffers it keeps and reuses, and gives each message as a
memoryview on that buffer, which goes back to the pool when the last view on it is gone. Both
call rcl's public C API on the handles rclpy created (``handle.pointer``), holding the handle so
that it is not destroyed meanwhile. Where librcl cannot be loaded they fall back to rclpy's own
raw calls (`available` says which is used).

`subscribe_serialized` is a subscription whose messages the executor does not take itself: it
waits on it (a `rclpy.waitable.Waitable`) and the node's callback gets the view and the time the
middleware received the message, with no copy in Python and no new 4 MB buffer per message.
"""
from __future__ import annotations

import ctypes
from typing import Any, Callable, Iterator

from rclpy.callback_groups import CallbackGroup
from rclpy.qos import QoSProfile
from rclpy.waitable import NumberOfEntities, Waitable

#: bytes given to rcl for a rmw_message_info_t (its first fields: source and received timestamps, int64 ns)
_MESSAGE_INFO_BYTES = 256
#: rcl_ret_t values (rcl/types.h)
RCL_RET_OK = 0
RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401


class _Allocator(ctypes.Structure):
    """rcutils_allocator_t."""

    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p), ("reallocate", ctypes.c_void_p),
                ("zero_allocate", ctypes.c_void_p), ("state", ctypes.c_void_p)]


class _SerializedMessage(ctypes.Structure):
    """rcl_serialized_message_t (= rmw_serialized_message_t = rcutils_uint8_array_t)."""

    _fields_ = [("buffer", ctypes.c_void_p), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", _Allocator)]


def _load() -> tuple[Any, Any] | None:
    """librcl and librcutils as rclpy loaded them (None when they cannot be found)."""
    import rclpy.impl.implementation_singleton  # noqa: F401 - loads librcl and librcutils into the process

    try:
        rcl, rcutils = ctypes.CDLL("librcl.so"), ctypes.CDLL("librcutils.so")
    except OSError:
        return None
    message = ctypes.POINTER(_SerializedMessage)
    rcl.rcl_publish_serialized_message.argtypes = (ctypes.c_void_p, message, ctypes.c_void_p)
    rcl.rcl_publish_serialized_message.restype = ctypes.c_int32
    rcl.rcl_take_serialized_message.argtypes = (ctypes.c_void_p, message, ctypes.c_void_p, ctypes.c_void_p)
    rcl.rcl_take_serialized_message.restype = ctypes.c_int32
    rcutils.rcutils_get_default_allocator.restype = _Allocator
    rcutils.rcutils_uint8_array_init.argtypes = (message, ctypes.c_size_t, ctypes.POINTER(_Allocator))
    rcutils.rcutils_uint8_array_init.restype = ctypes.c_int32
    rcutils.rcutils_uint8_array_fini.argtypes = (message,)
    rcutils.rcutils_uint8_array_fini.restype = ctypes.c_int32
    return rcl, rcutils


_LIBS = _load()
#: whether rcl is called directly (else rclpy's raw publish and take, with their copies)
available = _LIBS is not None


def _address(data: bytes | bytearray | memoryview) -> tuple[int, int, Any]:
    """(address, length, object keeping the memory alive) of a C-contiguous buffer of bytes."""
    import numpy as np

    view = np.frombuffer(data, dtype=np.uint8)
    return view.ctypes.data, view.size, view


def publish_serialized(publisher: Any, data: bytes | bytearray | memoryview) -> None:
    """Publish one serialized message (CDR with its encapsulation header) on an rclpy publisher.

    ``data`` is read in place; rcl has copied what it needs when this returns. Raises
    RuntimeError with rcl's return code when rcl refuses the message.
    """
    if _LIBS is None:
        publisher.publish(data if isinstance(data, bytes) else bytes(data))
        return
    rcl, rcutils = _LIBS
    address, length, keep = _address(data)
    message = _SerializedMessage(address, length, length, rcutils.rcutils_get_default_allocator())
    with publisher.handle:
        ret = rcl.rcl_publish_serialized_message(publisher.handle.pointer, ctypes.byref(message), None)
    del keep
    if ret != RCL_RET_OK:
        raise RuntimeError(f"rcl_publish_serialized_message on {publisher.topic_name} failed (rcl_ret_t {ret})")


class _Lease:
    """One rcl buffer lent out as a message view; back to its pool when the last view is gone."""

    def __init__(self, pool: list, message: _SerializedMessage):
        self.pool, self.message = pool, message

    def __del__(self) -> None:
        self.pool.append(self.message)


class SerializedTaker:
    """Takes serialized messages of one rclpy subscription into rcl buffers it reuses.

    Parameters
    ----------
    subscription : rclpy Subscription
        Any subscription (its ``raw`` flag does not matter: the bytes are taken as serialized).
    initial_capacity_bytes : int
        Size of a new buffer; rcl grows it to the first message that does not fit, and it keeps that size.
    """

    def __init__(self, subscription: Any, initial_capacity_bytes: int = 1 << 20):
        self.subscription = subscription
        self.initial_capacity_bytes = int(initial_capacity_bytes)
        self._free: list[_SerializedMessage] = []
        self._info = (ctypes.c_int64 * (_MESSAGE_INFO_BYTES // 8))()
        #: when the middleware received the last message taken (ns, system clock; 0 when it does not say)
        self.received_ns = 0

    def _buffer(self) -> _SerializedMessage:
        if self._free:
            return self._free.pop()
        _, rcutils = _LIBS
        message = _SerializedMessage()
        allocator = rcutils.rcutils_get_default_allocator()
        if rcutils.rcutils_uint8_array_init(ctypes.byref(message), self.initial_capacity_bytes,
                                            ctypes.byref(allocator)) != RCL_RET_OK:
            raise MemoryError(f"cannot allocate a {self.initial_capacity_bytes} B message buffer")
        return message

    def take(self) -> memoryview | bytes | None:
        """The next waiting message (a read-only view; ``bytes`` in the fallback), None when none is waiting.

        The view stays valid as long as it (or anything made from it) is referenced; its buffer is
        reused after that. Raises RuntimeError with rcl's return code when the take fails.
        """
        if _LIBS is None:
            with self.subscription.handle:
                taken = self.subscription.handle.take_message(self.subscription.msg_type, True)
            if taken is None:
                return None
            self.received_ns = int(taken[1]["received_timestamp"])
            return taken[0]
        rcl, _ = _LIBS
        message = self._buffer()
        ctypes.memset(self._info, 0, ctypes.sizeof(self._info))
        with self.subscription.handle:
            ret = rcl.rcl_take_serialized_message(self.subscription.handle.pointer, ctypes.byref(message),
                                                  ctypes.byref(self._info), None)
        if ret != RCL_RET_OK:
            self._free.append(message)
            if ret == RCL_RET_SUBSCRIPTION_TAKE_FAILED:
                return None
            raise RuntimeError(f"rcl_take_serialized_message on {self.subscription.topic_name} failed "
                               f"(rcl_ret_t {ret})")
        if message.buffer_capacity > self.initial_capacity_bytes:
            self.initial_capacity_bytes = message.buffer_capacity  # new buffers at once the size messages have
        self.received_ns = int(self._info[1])
        data = (ctypes.c_uint8 * message.buffer_length).from_address(message.buffer)
        data.lease = _Lease(self._free, message)  # lives as long as the array, i.e. every view made from it
        return memoryview(data).cast("B").toreadonly()

    def close(self) -> None:
        """Free the buffers that are not lent out (those that are stay allocated until the process ends)."""
        if _LIBS is None:
            return
        _, rcutils = _LIBS
        while self._free:
            rcutils.rcutils_uint8_array_fini(ctypes.byref(self._free.pop()))


class _LeftToWaitable(CallbackGroup):
    """The group of a subscription the executor must neither wait on nor take: its `SerializedSubscription` does."""

    def can_execute(self, entity: Any) -> bool:
        return False

    def beginning_execution(self, entity: Any) -> bool:
        return False

    def ending_execution(self, entity: Any) -> None:
        return None


class SerializedSubscription(Waitable):
    """A subscription whose messages reach ``callback(data, received_ns)`` as views (`SerializedTaker`).

    Made by `subscribe_serialized`. ``subscription`` is the rclpy subscription (topic name,
    publisher count); `take` and `take_all` take waiting messages in a callback (live input).
    """

    def __init__(self, node: Any, subscription: Any, callback: Callable[[Any, int], None]):
        super().__init__(node.default_callback_group)
        self.subscription = subscription
        self.taker = SerializedTaker(subscription)
        self.callback = callback
        self._index = 0

    def __enter__(self) -> None:
        self.subscription.handle.__enter__()

    def __exit__(self, *exc: object) -> None:
        self.subscription.handle.__exit__(*exc)

    def get_num_entities(self) -> NumberOfEntities:
        return NumberOfEntities(num_subs=1)

    def add_to_wait_set(self, wait_set: Any) -> None:
        self._index = wait_set.add_subscription(self.subscription.handle)

    def is_ready(self, wait_set: Any) -> bool:
        return wait_set.is_ready("subscription", self._index)

    def take(self) -> tuple[Any, int] | None:
        """The next waiting message and when it was received (ns, system clock), or None."""
        data = self.taker.take()
        return None if data is None else (data, self.taker.received_ns)

    def take_all(self) -> Iterator[tuple[Any, int]]:
        """Every message waiting now, oldest first, with its reception time (`take`)."""
        while (taken := self.take()) is not None:
            yield taken

    def take_data(self) -> tuple[Any, int] | None:
        return self.take()

    async def execute(self, taken: tuple[Any, int] | None) -> None:
        if taken is not None:
            self.callback(*taken)


def subscribe_serialized(node: Any, msg_type: type, topic: str, qos: QoSProfile,
                         callback: Callable[[Any, int], None]) -> SerializedSubscription:
    """Subscribe ``topic`` so that ``callback(data, received_ns)`` gets each serialized message as a view.

    ``data`` supports the buffer protocol (memoryview; ``bytes`` where rcl is not `available`)
    and stays valid while referenced; ``received_ns`` is the middleware's reception time (ns,
    system clock; 0 when the middleware does not tell).
    """
    subscription = node.create_subscription(msg_type, topic, lambda _message: None, qos, raw=True,
                                            callback_group=_LeftToWaitable())
    waitable = SerializedSubscription(node, subscription, callback)
    node.add_waitable(waitable)
    return waitable
