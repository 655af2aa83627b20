"""Hardware-in-the-loop: the one lockstep loop, firmware endpoint, host side, replay, recordings, campaign, guest."""
