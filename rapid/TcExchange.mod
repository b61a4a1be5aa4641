MODULE TcExchange
  ! toolcal tool-exchange handshake (docs/HANDSHAKE.md).
  !
  ! After a tool change the robot program calls TcAfterToolChange. The robot
  ! moves to the measurement pose and raises tcRequest; the toolcal service,
  ! which watches tcRequest (RWS subscription, or polling), digitizes and
  ! calibrates, writes the verified tooldata to tcNewTool, reads it back, and
  ! answers by setting tcStatus and then tcReply to the request number. The
  ! robot waits at most tcTimeout seconds and continues only on a verified
  ! tooldata; a refusal or a timeout stops with a message for the operator.

  ! Request number, raised by the robot (monotonic; never reset to 0 by toolcal).
  PERS num tcRequest:=0;
  ! Set by toolcal to the request number it answers, after tcStatus.
  PERS num tcReply:=0;
  ! 1 = new tooldata verified, 2 = refused, 3 = outside the bounds.
  PERS num tcStatus:=0;
  ! The tool the robot mounted, by name: set by TcAfterToolChange before it
  ! raises tcRequest; toolcal calibrates and writes that tool, refuses a
  ! tool it does not serve, and clears it with its answer
  ! (docs/HANDSHAKE.md, "Several tools").
  PERS string tcTool:="";
  ! Why toolcal refused (empty on success).
  PERS string tcMessage:="";
  ! The verified new tooldata, read back by toolcal before it answered.
  PERS tooldata tcNewTool:=[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]];
  ! The toolcal service that serves this controller ("id:heartbeat"), written
  ! by that service under mastership; a second service refuses to start while
  ! the heartbeat advances (docs/HANDSHAKE.md). Empty: nobody serves it.
  PERS string tcOwner:="";
  ! How long to wait for toolcal, s.
  CONST num tcTimeout:=300;
  ! Measurement pose of the flange (tool0, wobj0): Appendix D of the thesis,
  ! with the axis configuration an IRB 4400/60 reports there ([0,0,-1,1]):
  ! a MoveJ with another confdata stops with a configuration error or swings
  ! the arm into another configuration. Teach the cell's own pose instead
  ! (docs/HANDSHAKE.md).
  CONST robtarget pTcMeasure:=[[1150.8,28.7,1324.9],[0.707107,0,0.707107,0],[0,0,-1,1],[9E+09,9E+09,9E+09,9E+09,9E+09,9E+09]];

  PROC TcAfterToolChange(PERS tooldata tool)
    VAR num nSeq;
    VAR bool bTimeout;
    MoveJ pTcMeasure, v500, fine, tool0;
    nSeq := tcRequest + 1;
    tcStatus := 0;
    tcMessage := "";
    ! The name of the data object passed as tool (ArgName), before the request.
    tcTool := ArgName(tool);
    tcRequest := nSeq;
    WaitUntil tcReply = nSeq \MaxTime:=tcTimeout \TimeFlag:=bTimeout;
    IF bTimeout THEN
      ErrWrite "toolcal timeout", "No answer from toolcal within the timeout; the tool is not calibrated.";
      Stop;
    ELSEIF tcStatus = 1 THEN
      tool := tcNewTool;
      TPWrite "toolcal: new tooldata verified";
    ELSE
      ErrWrite "toolcal refused", tcMessage;
      Stop;
    ENDIF
  ENDPROC
ENDMODULE
