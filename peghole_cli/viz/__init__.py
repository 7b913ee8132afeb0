"""meshcat scenes from run directories (`peghole viz`) and from live runs (`LiveViewer`)."""
