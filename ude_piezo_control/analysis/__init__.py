"""analysis layer of ude_piezo_control."""
