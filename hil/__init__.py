"""Hardware in the loop: the simulated tram played to the real daemon (docs/hil.md).

- `hil.emulators`: the ADC (paced by its own clock, through `drivers.can_adc`) and
  the GPS receiver (NMEA on a pty), with their fault hooks;
- `hil.slcan_adapter`: an slcan (Lawicel) USB-CAN adapter on a pty;
- `hil.netns`: a private network namespace for python-can ``udp_multicast``; vcan0 probe;
- `hil.rigs`: the transports for a daemon in its own process, the daemon process,
  its sd_notify socket;
- `hil.tram`: the simulated tram (`SimulatedTram`, `load_simulated_run`) that
  ``roughlog run --simulate``, the looped daemon and the benches play;
- `hil.looped`: the real daemon in its own process, fed lap after lap;
- `hil.harness`: `run_hil`, the checks, the fault matrix (`roughlog hil`);
- `hil.faults`: ``--faults`` specs and the matrix cases;
- `hil.timewarp`: the daemon's monotonic clock scaled for ``--speedup``;
- `hil.receiver`: the daemon's CAN receive path alone (bench/hil.py);
- `hil.ptypair`: the pseudo-terminal pair;
- `hil.guest`: a qemu guest with real SocketCAN (vcan0), no network device, for hosts
  whose kernel has none: build and cache it, run a command in it;
- `hil.vm`: ``roughlog hil --bus vcan --vm``: the daemon and the emulators played inside
  that guest on its vcan0, the simulation and the checks on the host.
"""
