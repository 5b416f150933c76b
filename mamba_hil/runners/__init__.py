"""The runners: the real-time daemon and the lockstep, dynamic and fault-campaign runs, over one run loop; the
simulated robot on the wall clock (`sim`, for `mamba-hil sim` and `run --with-sim`) and the modules-only HIL rig
(`modules_rig`)."""
