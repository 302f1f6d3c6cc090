"""plant_emulator"""
