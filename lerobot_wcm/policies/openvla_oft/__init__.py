"""`openvla_oft`: OpenVLA-OFT as a native LeRobot policy (plain transformers + timm, no remote code)."""
