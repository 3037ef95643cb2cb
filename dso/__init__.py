"""DSO: the restoration plan, switching sequence, permissions and grid (re)connection logic
(layer 1), and the DSO role (``dso.role``, layer 3).

The plan logic imports only numpy/scipy, gridswarm.plant data types and gridswarm.dso itself: no
Zenoh, no message type, no process. ``dso.role`` may import the wire and the role skeleton."""
