/* QEMU mps2-an386 (Cortex-M4F). The board has 4 MiB of code SSRAM at 0x0 and 4 MiB of data
   SSRAM at 0x20000000; we use what an STM32F4-class part has, so the footprints reported
   are the ones that must fit real hardware: 1 MiB of flash (firmware; the policy blob is
   written at 0x00100000 at boot by QEMU's loader device, see README.md) and 128 KiB of RAM. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 1M
  RAM   : ORIGIN = 0x20000000, LENGTH = 128K
}
