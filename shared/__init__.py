"""What every part of visflock imports: the pure model core, panoramas, metrics and configuration.

Nothing here opens a socket, starts a thread or touches hardware; importing it is cheap.
"""
