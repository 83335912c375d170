"""roughlog drivers: the hardware edge (ADC over CAN or serial, GPS NMEA)."""
