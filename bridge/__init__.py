"""The communication side of a run.

Layer 2, the wire: ``messages`` (one definition per message type), ``keys`` (key expressions),
``session`` (Zenoh set-up), ``links`` (the link emulator), ``routes`` (which graph each
message travels), ``lag`` (the streaming histogram of measured delays). They may import layer 1 data types
(gridswarm.scenario) but hold no control law and no physics, and import no role.

Layer 3, roles: ``role`` (the skeleton every process stands on), ``network`` (the bridge
process), ``recorder``, ``router``. A role imports the wire, the skeleton and layer 1; never
another role."""
