"""services/disturbance"""
