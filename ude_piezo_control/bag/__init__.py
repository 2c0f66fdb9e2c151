"""bag layer of ude_piezo_control."""
