<?xml version="1.0"?>
<package format="2">
  <name>drake_tacto</name>
  <version>0.1.0</version>
  <description>drake-tacto models: OpenMANIPULATOR-X, underactuated gripper, BioIn-Tacto-like tactile module, objects.</description>
  <maintainer email="drake-tacto@example.org">drake-tacto</maintainer>
  <license>BSD-3-Clause</license>
</package>
