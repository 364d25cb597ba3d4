"""Vehicle profiles: a scenario identified on one vehicle (offboard calibrate), with who that vehicle is.

Its job: the vehicle's identity as its own messages say (identity), where profiles are kept and which one a
vehicle has (store), and whether a scenario is certified on the vehicle about to be flown (certify).
May import: offboard.link (to ask the vehicle), offboard.vocab, offboard.control.scenario (types only).
Imported by: offboard.commands (calibrate, fly).
"""

from offboard.profiles.certify import Certification, Verdict, certify
from offboard.profiles.identity import VehicleIdentity, read_identity
from offboard.profiles.store import find_profile, profile_dir, profile_path

__all__ = ["Certification", "Verdict", "VehicleIdentity", "certify", "find_profile", "profile_dir", "profile_path",
           "read_identity"]
