# rosdep keys that ctsdr's package.xml uses and rosdistro's rosdep/python.yaml does not
# list (checked against rosdistro of 2026-08-22). Register once per machine:
#   echo "yaml file://$PWD/rosdep/ctsdr.yaml" | sudo tee /etc/ros/rosdep/sources.list.d/50-ctsdr.list
#   rosdep update
# Versions are pinned in requirements.txt (test/test_package_deps.py checks both agree).
python3-mcap-pip:
  debian:
    pip:
      packages: [mcap]
  ubuntu:
    pip:
      packages: [mcap]
python3-pysimdjson-pip:
  debian:
    pip:
      packages: [pysimdjson]
  ubuntu:
    pip:
      packages: [pysimdjson]
