"""The real bench: the Arduino Mega 2560 firmware's protocol and the pyserial driver."""
