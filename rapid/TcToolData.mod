MODULE TcToolData
  ! toolcal: the calibrated tools of this cell.
  ! Load once into T_ROB1. toolcal writes the values over RWS
  ! (symbol set + set-syncpers) or by exporting a replacement value with
  ! `toolcal export RESULT.json --tool NAME --in-place TcToolData.mod`.
  ! Initial values are the CAD nominals; robhold TRUE, load kept as measured
  ! by LoadIdentify.
  PERS tooldata tRivetGun:=[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]];
  ! Before-calibration backup, written by toolcal before every update.
  PERS tooldata tRivetGunPrev:=[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]];
ENDMODULE
