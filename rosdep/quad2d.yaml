# rosdep keys package.xml uses that rosdistro's rosdep/python.yaml does not define (PyPI
# packages; the versions setup.cfg allows). Register once per machine (docs/install.md):
#   echo "yaml file://$PWD/rosdep/quad2d.yaml" | sudo tee /etc/ros/rosdep/sources.list.d/50-quad2d.list
#   rosdep update
python3-osqp-pip:
  debian:
    pip:
      packages: [osqp]
  ubuntu:
    pip:
      packages: [osqp]
python3-piqp-pip:
  debian:
    pip:
      packages: [piqp]
  ubuntu:
    pip:
      packages: [piqp]
python3-mcap-pip:
  debian:
    pip:
      packages: [mcap]
  ubuntu:
    pip:
      packages: [mcap]
