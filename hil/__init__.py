"""CAN hardware-in-the-loop: the plant node and the controller node over CAN (docs/hil.md).

Modules, bottom up:

* :mod:`hil.dbc` — ``configs/can/emt.dbc`` (cantools) and its AUTOSAR E2E profile 1 convention;
* :mod:`hil.codec` — :mod:`emtmpc.messages` to frames and back (SI inside, edge units on the bus);
* :mod:`hil.receive` — a receiver's verdict on every frame (E2E, alive counter, stage, range);
* :mod:`hil.faults` — fault profiles, the seeded schedule, the transmit-side injector;
* :mod:`hil.endpoints` — the two ends of the protocol as state machines over frames;
* :mod:`hil.ratelog` — rejected frames counted by kind and logged at a limited rate;
* :mod:`hil.secoc` — frame authentication (AES-128-CMAC authenticator frames, freshness, keys);
* :mod:`hil.transport` — buses by configuration (remote hub, socketcan, virtual, udp_multicast);
* :mod:`hil.link` — the ``dbc`` link and the plant's CAN link with its two clocks;
* :mod:`hil.serve` — the controller's process loop; :mod:`hil.local` — both in one process;
* :mod:`hil.record`, :mod:`hil.replay` — bus logs through ``can.Logger`` and their replay;
* :mod:`hil.process` — the node processes and ``emt hil run``; :mod:`hil.bench` — the timing;
* :mod:`hil.junit` — a run's verdicts as JUnit XML; :mod:`hil.export` — a log's signals as MF4.
"""
