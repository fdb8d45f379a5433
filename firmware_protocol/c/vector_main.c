/* Generated from ewb.dbc by firmware_protocol/gen_c_extras.py -- do not edit.
 * Test-vector driver: see gen_c_extras.py for the stdin/stdout format. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "ewb.h"
#include "ewb_e2e.h"
#include "ewb_protocol.h"

#define MAX_TOKENS 64

static int vec_pc_e_stop(char **tok, int ntok, unsigned counter, uint8_t *buf)
{
    struct ewb_pc_e_stop_t msg;
    int i, n;
    ewb_pc_e_stop_init(&msg);
    for (i = 0; i < ntok; i++) {
        char *eq = strchr(tok[i], '=');
        double v;
        if (eq == NULL) { return -1; }
        *eq = '\0';
        v = strtod(eq + 1, NULL);
        if (0) {
        } else if (strcmp(tok[i], "PcEStop_Active") == 0) {
            msg.pc_e_stop_active = ewb_pc_e_stop_pc_e_stop_active_encode(v);
        } else {
            fprintf(stderr, "unknown signal %s\n", tok[i]);
            return -1;
        }
    }
    msg.pc_e_stop_counter = (uint8_t)counter;
    msg.pc_e_stop_crc = 0u;
    n = ewb_pc_e_stop_pack(buf, &msg, EWB_PC_E_STOP_LENGTH);
    if (n < 0) { return n; }
    ewb_e2e_protect(buf, (size_t)n, EWB_PC_E_STOP_FRAME_ID, EWB_PC_E_STOP_CRC_BYTE);
    return n;
}

static int vec_drv_e_stop(char **tok, int ntok, unsigned counter, uint8_t *buf)
{
    struct ewb_drv_e_stop_t msg;
    int i, n;
    ewb_drv_e_stop_init(&msg);
    for (i = 0; i < ntok; i++) {
        char *eq = strchr(tok[i], '=');
        double v;
        if (eq == NULL) { return -1; }
        *eq = '\0';
        v = strtod(eq + 1, NULL);
        if (0) {
        } else if (strcmp(tok[i], "DrvEStop_Active") == 0) {
            msg.drv_e_stop_active = ewb_drv_e_stop_drv_e_stop_active_encode(v);
        } else {
            fprintf(stderr, "unknown signal %s\n", tok[i]);
            return -1;
        }
    }
    msg.drv_e_stop_counter = (uint8_t)counter;
    msg.drv_e_stop_crc = 0u;
    n = ewb_drv_e_stop_pack(buf, &msg, EWB_DRV_E_STOP_LENGTH);
    if (n < 0) { return n; }
    ewb_e2e_protect(buf, (size_t)n, EWB_DRV_E_STOP_FRAME_ID, EWB_DRV_E_STOP_CRC_BYTE);
    return n;
}

static int vec_pc_fault_reset(char **tok, int ntok, unsigned counter, uint8_t *buf)
{
    struct ewb_pc_fault_reset_t msg;
    int i, n;
    ewb_pc_fault_reset_init(&msg);
    for (i = 0; i < ntok; i++) {
        char *eq = strchr(tok[i], '=');
        double v;
        if (eq == NULL) { return -1; }
        *eq = '\0';
        v = strtod(eq + 1, NULL);
        if (0) {
        } else if (strcmp(tok[i], "FltRst_Request") == 0) {
            msg.flt_rst_request = ewb_pc_fault_reset_flt_rst_request_encode(v);
        } else {
            fprintf(stderr, "unknown signal %s\n", tok[i]);
            return -1;
        }
    }
    msg.flt_rst_counter = (uint8_t)counter;
    msg.flt_rst_crc = 0u;
    n = ewb_pc_fault_reset_pack(buf, &msg, EWB_PC_FAULT_RESET_LENGTH);
    if (n < 0) { return n; }
    ewb_e2e_protect(buf, (size_t)n, EWB_PC_FAULT_RESET_FRAME_ID, EWB_PC_FAULT_RESET_CRC_BYTE);
    return n;
}

static int vec_pc_driver_cmd(char **tok, int ntok, unsigned counter, uint8_t *buf)
{
    struct ewb_pc_driver_cmd_t msg;
    int i, n;
    ewb_pc_driver_cmd_init(&msg);
    for (i = 0; i < ntok; i++) {
        char *eq = strchr(tok[i], '=');
        double v;
        if (eq == NULL) { return -1; }
        *eq = '\0';
        v = strtod(eq + 1, NULL);
        if (0) {
        } else if (strcmp(tok[i], "Cmd_OutputEnable") == 0) {
            msg.cmd_output_enable = ewb_pc_driver_cmd_cmd_output_enable_encode(v);
        } else if (strcmp(tok[i], "Cmd_Mode") == 0) {
            msg.cmd_mode = ewb_pc_driver_cmd_cmd_mode_encode(v);
        } else if (strcmp(tok[i], "Cmd_Voltage") == 0) {
            msg.cmd_voltage = ewb_pc_driver_cmd_cmd_voltage_encode(v);
        } else {
            fprintf(stderr, "unknown signal %s\n", tok[i]);
            return -1;
        }
    }
    msg.cmd_counter = (uint8_t)counter;
    msg.cmd_crc = 0u;
    n = ewb_pc_driver_cmd_pack(buf, &msg, EWB_PC_DRIVER_CMD_LENGTH);
    if (n < 0) { return n; }
    ewb_e2e_protect(buf, (size_t)n, EWB_PC_DRIVER_CMD_FRAME_ID, EWB_PC_DRIVER_CMD_CRC_BYTE);
    return n;
}

static int vec_drv_telemetry(char **tok, int ntok, unsigned counter, uint8_t *buf)
{
    struct ewb_drv_telemetry_t msg;
    int i, n;
    ewb_drv_telemetry_init(&msg);
    for (i = 0; i < ntok; i++) {
        char *eq = strchr(tok[i], '=');
        double v;
        if (eq == NULL) { return -1; }
        *eq = '\0';
        v = strtod(eq + 1, NULL);
        if (0) {
        } else if (strcmp(tok[i], "Tlm_DriverState") == 0) {
            msg.tlm_driver_state = ewb_drv_telemetry_tlm_driver_state_encode(v);
        } else if (strcmp(tok[i], "Tlm_OutputEnabled") == 0) {
            msg.tlm_output_enabled = ewb_drv_telemetry_tlm_output_enabled_encode(v);
        } else if (strcmp(tok[i], "Tlm_FaultActive") == 0) {
            msg.tlm_fault_active = ewb_drv_telemetry_tlm_fault_active_encode(v);
        } else if (strcmp(tok[i], "Tlm_EncoderCounts") == 0) {
            msg.tlm_encoder_counts = ewb_drv_telemetry_tlm_encoder_counts_encode(v);
        } else if (strcmp(tok[i], "Tlm_Current") == 0) {
            msg.tlm_current = ewb_drv_telemetry_tlm_current_encode(v);
        } else if (strcmp(tok[i], "Tlm_ClampForce") == 0) {
            msg.tlm_clamp_force = ewb_drv_telemetry_tlm_clamp_force_encode(v);
        } else {
            fprintf(stderr, "unknown signal %s\n", tok[i]);
            return -1;
        }
    }
    msg.tlm_counter = (uint8_t)counter;
    msg.tlm_crc = 0u;
    n = ewb_drv_telemetry_pack(buf, &msg, EWB_DRV_TELEMETRY_LENGTH);
    if (n < 0) { return n; }
    ewb_e2e_protect(buf, (size_t)n, EWB_DRV_TELEMETRY_FRAME_ID, EWB_DRV_TELEMETRY_CRC_BYTE);
    return n;
}

static int vec_drv_status(char **tok, int ntok, unsigned counter, uint8_t *buf)
{
    struct ewb_drv_status_t msg;
    int i, n;
    ewb_drv_status_init(&msg);
    for (i = 0; i < ntok; i++) {
        char *eq = strchr(tok[i], '=');
        double v;
        if (eq == NULL) { return -1; }
        *eq = '\0';
        v = strtod(eq + 1, NULL);
        if (0) {
        } else if (strcmp(tok[i], "Sts_DriverState") == 0) {
            msg.sts_driver_state = ewb_drv_status_sts_driver_state_encode(v);
        } else if (strcmp(tok[i], "Sts_OutputEnabled") == 0) {
            msg.sts_output_enabled = ewb_drv_status_sts_output_enabled_encode(v);
        } else if (strcmp(tok[i], "Sts_FaultActive") == 0) {
            msg.sts_fault_active = ewb_drv_status_sts_fault_active_encode(v);
        } else if (strcmp(tok[i], "Sts_Flt_CmdTimeout") == 0) {
            msg.sts_flt_cmd_timeout = ewb_drv_status_sts_flt_cmd_timeout_encode(v);
        } else if (strcmp(tok[i], "Sts_Flt_BadCrc") == 0) {
            msg.sts_flt_bad_crc = ewb_drv_status_sts_flt_bad_crc_encode(v);
        } else if (strcmp(tok[i], "Sts_Flt_CounterError") == 0) {
            msg.sts_flt_counter_error = ewb_drv_status_sts_flt_counter_error_encode(v);
        } else if (strcmp(tok[i], "Sts_Flt_Overcurrent") == 0) {
            msg.sts_flt_overcurrent = ewb_drv_status_sts_flt_overcurrent_encode(v);
        } else if (strcmp(tok[i], "Sts_Flt_Overvoltage") == 0) {
            msg.sts_flt_overvoltage = ewb_drv_status_sts_flt_overvoltage_encode(v);
        } else if (strcmp(tok[i], "Sts_Flt_Undervoltage") == 0) {
            msg.sts_flt_undervoltage = ewb_drv_status_sts_flt_undervoltage_encode(v);
        } else if (strcmp(tok[i], "Sts_Flt_Overtemperature") == 0) {
            msg.sts_flt_overtemperature = ewb_drv_status_sts_flt_overtemperature_encode(v);
        } else if (strcmp(tok[i], "Sts_Flt_EStop") == 0) {
            msg.sts_flt_e_stop = ewb_drv_status_sts_flt_e_stop_encode(v);
        } else if (strcmp(tok[i], "Sts_Flt_Internal") == 0) {
            msg.sts_flt_internal = ewb_drv_status_sts_flt_internal_encode(v);
        } else if (strcmp(tok[i], "Sts_SupplyVoltage") == 0) {
            msg.sts_supply_voltage = ewb_drv_status_sts_supply_voltage_encode(v);
        } else if (strcmp(tok[i], "Sts_Temperature") == 0) {
            msg.sts_temperature = ewb_drv_status_sts_temperature_encode(v);
        } else if (strcmp(tok[i], "Sts_ProtocolVersion") == 0) {
            msg.sts_protocol_version = ewb_drv_status_sts_protocol_version_encode(v);
        } else {
            fprintf(stderr, "unknown signal %s\n", tok[i]);
            return -1;
        }
    }
    msg.sts_counter = (uint8_t)counter;
    msg.sts_crc = 0u;
    n = ewb_drv_status_pack(buf, &msg, EWB_DRV_STATUS_LENGTH);
    if (n < 0) { return n; }
    ewb_e2e_protect(buf, (size_t)n, EWB_DRV_STATUS_FRAME_ID, EWB_DRV_STATUS_CRC_BYTE);
    return n;
}

static void counters(char **tok, int ntok)
{
    ewb_e2e_counter_checker_t chk;
    static const char *names[] = {"INITIAL", "OK", "REPEATED", "JUMP"};
    int i;
    ewb_e2e_counter_init(&chk);
    for (i = 0; i < ntok; i++) {
        uint8_t lost = 0u;
        ewb_e2e_counter_status_t st = ewb_e2e_counter_check(&chk, (uint8_t)atoi(tok[i]), &lost);
        printf("%s%s:%u", i ? " " : "", names[st], (unsigned)lost);
    }
    printf("\n");
}

int main(void)
{
    char line[4096];
    while (fgets(line, sizeof(line), stdin) != NULL) {
        char *tok[MAX_TOKENS];
        int ntok = 0, n = -1, i;
        unsigned id = 0u;
        uint8_t buf[8];
        char *p = strtok(line, " \t\r\n");
        while (p != NULL && ntok < MAX_TOKENS) { tok[ntok++] = p; p = strtok(NULL, " \t\r\n"); }
        if (ntok == 0) { continue; }
        if (strcmp(tok[0], "COUNTERS") == 0) { counters(tok + 1, ntok - 1); fflush(stdout); continue; }
        if (ntok < 2) { printf("ERROR\n"); continue; }
        if (0) {
        } else if (strcmp(tok[0], "PC_EStop") == 0) {
            id = EWB_PC_E_STOP_FRAME_ID; n = vec_pc_e_stop(tok + 2, ntok - 2, (unsigned)atoi(tok[1]), buf);
        } else if (strcmp(tok[0], "DRV_EStop") == 0) {
            id = EWB_DRV_E_STOP_FRAME_ID; n = vec_drv_e_stop(tok + 2, ntok - 2, (unsigned)atoi(tok[1]), buf);
        } else if (strcmp(tok[0], "PC_FaultReset") == 0) {
            id = EWB_PC_FAULT_RESET_FRAME_ID; n = vec_pc_fault_reset(tok + 2, ntok - 2, (unsigned)atoi(tok[1]), buf);
        } else if (strcmp(tok[0], "PC_DriverCmd") == 0) {
            id = EWB_PC_DRIVER_CMD_FRAME_ID; n = vec_pc_driver_cmd(tok + 2, ntok - 2, (unsigned)atoi(tok[1]), buf);
        } else if (strcmp(tok[0], "DRV_Telemetry") == 0) {
            id = EWB_DRV_TELEMETRY_FRAME_ID; n = vec_drv_telemetry(tok + 2, ntok - 2, (unsigned)atoi(tok[1]), buf);
        } else if (strcmp(tok[0], "DRV_Status") == 0) {
            id = EWB_DRV_STATUS_FRAME_ID; n = vec_drv_status(tok + 2, ntok - 2, (unsigned)atoi(tok[1]), buf);
        }
        if (n < 0) { printf("ERROR\n"); fflush(stdout); continue; }
        printf("%03X ", id);
        for (i = 0; i < n; i++) { printf("%02x", buf[i]); }
        printf("\n");
        fflush(stdout);
    }
    return 0;
}
