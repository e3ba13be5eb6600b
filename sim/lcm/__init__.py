"""The arm over LCM, as Drake's iiwa driver (drake-iiwa-driver's `kuka_driver`) speaks it: the driver's rules
(`driver_rules`), a Drake simulation that behaves like the driver (`sim_driver`, for tests and for trying the
real path without a robot) and the client that commands an arm safely through it (`iiwa_arm`)."""
