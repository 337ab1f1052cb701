"""The AR.Drone 2 link: the only part of dronestab that talks to the drone (AT, navdata, PaVE/H.264)."""
