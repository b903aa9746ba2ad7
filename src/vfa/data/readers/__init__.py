"""One streaming reader per driving-video format; :func:`vfa.data.rgbd_io.open_rgbd` picks one."""
