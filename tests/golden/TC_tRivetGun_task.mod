MODULE TC_tRivetGun
  ! toolcal 0.1.0: calibrated tooldata tRivetGun
  ! written 2026-12-12T16:40:00Z (UTC)
  ! measurement set sha256:0123456789abcdef (fixtures/virtual-cell)
  ! method lm
  ! fit flange_circle: rms 0.1257 mm, 58 points
  ! fit barrel_cylinder: rms 0.09431 mm, 549 points
  ! change from nominal in the nominal tool frame, 1 sigma;
  !   * calibrated, - kept nominal (not observable from the inputs):
  !   * dx    -0.6003 mm  +- 0.1159
  !   * dy    -0.6773 mm  +- 0.1112
  !   * dz    +0.4398 mm  +- 0.0465
  !   * rx    -1.1169 deg +- 0.0172
  !   * ry    -0.0066 deg +- 0.0181
  !   - rz    +0.0000 deg
  ! TCP moved 1.006 mm, orientation changed 1.117 deg: within the validation bounds
  ! nominal [TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]
  ! LOAD: where tRivetGun is already PERS in a loaded module,
  !   loading this one keeps the OLD value: update that module
  !   (toolcal export --in-place) or unload it first
  ! tframe EulerZYX [deg] EZ=0 EY=-0.00659526 EX=-1.11686
  TASK PERS tooldata tRivetGun:=[TRUE,[[-0.600342,-0.677263,370.94],[0.999953,-0.00974629,-5.75518E-05,-5.60944E-07]],[5,[0,0,120],[1,0,0,0],0,0,0]];
ENDMODULE
